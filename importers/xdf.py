"""XDF both ways: a run (or one recording) to one XDF file, and an XDF file to a handle recording.

``export_xdf``: every stream of every recording becomes an XDF stream named
``<client_id>/<stream>`` (channel labels and units from the catalog or the source's
declaration), time stamps the samples' ``t_ns`` in Unix seconds (float64: within 0.25 µs
for today's dates), and each recording's events (notes, markers, outages) a string stream
``<client_id>/events``. Each stream header names that clock (``desc/handle/clock`` =
``unix``) and carries the recording's header as JSON, so pyxdf users and the import
below know what they hold. Unsigned integer samples are written in the next wider
signed format (XDF has none unsigned): every value exact.

``import_xdf``: an XDF file (LabRecorder's) read with pyxdf (clock offsets applied)
becomes one recording of the source device ``lsl`` in both formats: each regular
numeric stream a source stream ``lsl/<name>``, each string stream marker events. LSL
time stamps are seconds of the recording host's LSL clock; they are placed on the Unix
clock through the file header's ``datetime`` (to the second, as LabRecorder writes it)
at the earliest time stamp, and the offset used is kept in the header
(``config["xdf"]``) — relative times are exact. A file written by ``export_xdf`` keeps
its Unix stamps.
"""

from __future__ import annotations

import json
import os
from dataclasses import dataclass, field
from datetime import datetime
from pathlib import Path
from typing import Any

import numpy as np

from acq_common.errors import FormatError
from formats import open_writer
from formats import source_streams as ss
from formats.catalog import LSL_DEVICE, StreamSpec
from formats.frames import FrameBlock
from formats.meta import SOURCE_MARKER, Event, Header
from formats.recording import Recording
from formats.xdf import XdfStream, XdfWriter
from formats.xdf.writer import XDF_FORMATS

from .loading import load

WIDER = {"uint8": "int16", "uint16": "int32", "uint32": "int64"}  # XDF has no unsigned formats
UNIX_CLOCK = "unix"


@dataclass
class XdfResult:
    """What a conversion wrote: per stream its sample count, and what it left out."""

    output: str
    counts: dict[str, int] = field(default_factory=dict)
    skipped: list[str] = field(default_factory=list)
    outputs: list[str] = field(default_factory=list)


# -- handle -> XDF ---------------------------------------------------------------
def recordings_of(source: str | os.PathLike) -> list[Path]:
    """The recordings a conversion takes: a file, or every client's file of a run folder
    (its MCAP file where a client has both)."""
    src = Path(source)
    if src.is_file():
        return [src]
    if not src.is_dir():
        raise FormatError(f"{src}: no such file or folder")
    files = {}
    for p in sorted(src.iterdir()):
        if p.suffix in (".mcap", ".xml") and (p.stem not in files or p.suffix == ".mcap"):
            files[p.stem] = p
    if not files:
        raise FormatError(f"{src}: no .mcap or .xml recordings in this folder (give a run folder or a file)")
    return list(files.values())


def export_xdf(source: str | os.PathLike, output: str | os.PathLike, *, force: bool = False) -> XdfResult:
    """Write the recording(s) of ``source`` (a file or a run folder) to the XDF file ``output``."""
    output = os.fspath(output)
    if os.path.exists(output) and not force:
        raise FormatError(f"{output}: already exists (use --force to replace it)")
    recs = [load(p) for p in recordings_of(source)]
    result = XdfResult(output)
    part = output + ".part"
    try:
        with XdfWriter(part, {"datetime": _iso(min(_first_ns(r) for r in recs)), "writer": "handle-acq"}) as w:
            for rec in recs:
                _export_recording(w, rec, result)
        os.replace(part, output)
    except BaseException:
        if os.path.exists(part):
            os.remove(part)
        raise
    return result


def _first_ns(rec: Recording) -> int:
    firsts = [int(s.t_ns[0]) for s in rec.streams.values() if len(s)]
    return min(firsts) if firsts else int(rec.header.created_ns)


def _iso(t_ns: int) -> str:
    return datetime.fromtimestamp(t_ns / 1e9).astimezone().isoformat(timespec="seconds")


def _export_recording(w: XdfWriter, rec: Recording, result: XdfResult) -> None:
    h = rec.header
    meta = {"client_id": h.client_id, "device": h.device, "clock": UNIX_CLOCK,
            "header": json.dumps(h.to_dict(), sort_keys=True, default=str)}
    for name, s in rec.streams.items():
        spec: StreamSpec = s.spec
        fmt = WIDER.get(spec.dtype.name, spec.dtype.name)
        units = [spec.units] * spec.width
        st = XdfStream(name=f"{h.client_id}/{name}", type=h.device, channel_format=XDF_FORMATS[fmt],
                       channels=[{"label": c, "unit": u, "type": h.device} for c, u in zip(spec.channels, units)],
                       nominal_srate=spec.rate_hz, source_id=f"handle:{h.client_id}:{name}",
                       desc={"handle": {**meta, "stream": name, "dtype": spec.dtype.name,
                                        "shape": " ".join(map(str, spec.shape))}})
        sid = w.add_stream(st)
        w.write_numeric(sid, s.t_ns / 1e9, np.asarray(s.values).reshape(len(s), -1).astype(fmt))
        result.counts[st.name] = len(s)
    if rec.events:
        st = XdfStream(name=f"{h.client_id}/events", type="Markers", channel_format="string",
                       channels=[{"label": "event", "unit": "", "type": "Markers"}], nominal_srate=0.0,
                       source_id=f"handle:{h.client_id}:events", desc={"handle": {**meta, "stream": "events"}})
        sid = w.add_stream(st)
        ev = sorted(rec.events, key=lambda e: e.t_ns)
        w.write_strings(sid, [e.t_ns / 1e9 for e in ev], [event_text(e) for e in ev])
        result.counts[st.name] = len(ev)


def event_text(e: Event) -> str:
    """An event as one marker string: a marker's own text; any other event ``[kind] text``."""
    return e.text if e.kind == SOURCE_MARKER else f"[{e.kind}] {e.text}"


# -- XDF -> handle ---------------------------------------------------------------
def import_xdf(source: str | os.PathLike, outdir: str | os.PathLike, *, force: bool = False) -> XdfResult:
    """Read the XDF file ``source`` into ``outdir/<name>.mcap`` and ``.xml`` (device ``lsl``)."""
    try:
        import pyxdf
    except ImportError as exc:
        raise FormatError("reading XDF needs pyxdf (pip install 'handle-acq[xdf]')") from exc
    src = Path(source)
    try:
        streams, file_header = pyxdf.load_xdf(str(src), synchronize_clocks=True, dejitter_timestamps=False)
    except Exception as exc:  # noqa: BLE001 - pyxdf raises many kinds for a damaged file
        raise FormatError(f"{src}: not a readable XDF file: {type(exc).__name__}: {exc}") from exc
    out = Path(outdir)
    out.mkdir(parents=True, exist_ok=True)
    paths = [out / f"{src.stem}{sfx}" for sfx in (".mcap", ".xml")]
    existing = [str(p) for p in paths if p.exists()]
    if existing and not force:
        raise FormatError(f"{', '.join(existing)}: already exist(s) (use --force to replace)")
    result = XdfResult(str(out))
    offset_ns = _unix_offset_ns(streams, file_header)
    blocks: list[FrameBlock] = []
    events: list[Event] = []
    specs: list[StreamSpec] = []
    info: dict[str, Any] = {}
    for st in streams:
        _import_stream(st, offset_ns, blocks, events, specs, info, result)
    if not specs and not events:
        raise FormatError(f"{src}: no stream with samples to import ({'; '.join(result.skipped) or 'empty'})")
    header = Header(device=LSL_DEVICE, streams=[s.name for s in specs], client_id=src.stem, device_info=info,
                    config={ss.CONFIG_KEY: [ss.to_dict(s) for s in specs],
                            "xdf": {"source": src.name, "unix_minus_lsl_ns": offset_ns, "skipped": result.skipped}})
    for p in paths:
        with open_writer(p, header) as w:
            for b in blocks:
                w.write_block(b)
            for e in sorted(events, key=lambda e: e.t_ns):
                w.add_event(e)
        result.outputs.append(str(p))
    return result


def _unix_offset_ns(streams: list[dict], file_header: dict) -> int:
    """Unix ns minus LSL-clock ns: 0 for a file of Unix stamps (export_xdf's), else from its datetime."""
    if all(_handle_desc(s).get("clock") == UNIX_CLOCK for s in streams if len(s.get("time_stamps", []))):
        return 0
    stamps = [float(s["time_stamps"][0]) for s in streams if len(s.get("time_stamps", []))]
    text = ((file_header.get("info") or {}).get("datetime") or [""])[0]
    try:
        start = datetime.fromisoformat(text.replace("Z", "+00:00"))
    except ValueError as exc:
        raise FormatError(f"the XDF file header has no usable datetime ({text!r}): cannot place its LSL "
                          "time stamps on the Unix clock") from exc
    return int(round(start.timestamp() * 1e9)) - int(round(min(stamps, default=0.0) * 1e9))


def _handle_desc(st: dict) -> dict:
    desc = (st.get("info") or {}).get("desc") or [None]
    node = (desc[0] or {}).get("handle") if isinstance(desc[0], dict) else None
    return {k: v[0] for k, v in (node[0] if node else {}).items() if isinstance(v, list) and v}


def _first(info: dict, key: str, default: str = "") -> str:
    v = info.get(key) or [default]
    return str(v[0]) if v[0] is not None else default


def _import_stream(st: dict, offset_ns: int, blocks, events, specs, info, result: XdfResult) -> None:
    i = st["info"]
    name, fmt = _first(i, "name", "stream"), _first(i, "channel_format")
    stamps = np.asarray(st.get("time_stamps", []), dtype=np.float64)
    t_ns = np.rint(stamps * 1e9).astype(np.int64) + offset_ns
    if fmt == "string":
        for t, v in zip(t_ns.tolist(), st["time_series"]):
            events.append(Event(int(t), SOURCE_MARKER, text=" ".join(map(str, v)), detail={"lsl_stream": name}))
        result.counts[name] = len(t_ns)
        return
    rate = float(_first(i, "nominal_srate", "0") or 0)
    if rate <= 0 or fmt not in {v for v in XDF_FORMATS.values()} - {"string"}:
        result.skipped.append(f"{name}: {fmt} at {rate:g} Hz (only regular numeric and string streams are imported)")
        return
    chans = _channels(i)
    labels, units = [_first(c, "label") for c in chans], [_first(c, "unit") for c in chans]
    values = np.asarray(st["time_series"])
    n_ch = int(_first(i, "channel_count", "1"))
    labels = (labels + [""] * n_ch)[:n_ch]
    dtype = "float32" if fmt == "float32" else "float64"
    signal = ss.safe_signal(name)
    while any(s.signal == signal for s in specs):
        signal += "_2"
    spec = ss.declare(ss.make_spec(LSL_DEVICE, signal, dtype=dtype, channels=labels,
                                   units="; ".join(dict.fromkeys(u for u in units if u)), rate_hz=rate,
                                   description=f"XDF stream {name!r} of type {_first(i, 'type')!r}"))
    specs.append(spec)
    info[f"{spec.signal}.info"] = json.dumps({k: v for k, v in i.items() if k != "desc"}, default=str)
    seq = _sample_clock_seq(stamps, rate)
    blocks.append(FrameBlock(spec.name, t_ns, seq, values.reshape(len(t_ns), n_ch).astype(dtype)))
    result.counts[name] = len(t_ns)


def _channels(info: dict) -> list[dict]:
    """The ``desc/channels/channel`` entries of a pyxdf stream info (none when absent)."""
    desc = (info.get("desc") or [None])[0]
    if not isinstance(desc, dict):
        return []
    channels = (desc.get("channels") or [None])[0]
    return [c for c in (channels or {}).get("channel", []) if isinstance(c, dict)] if isinstance(channels, dict) else []


def _sample_clock_seq(stamps: np.ndarray, rate: float) -> np.ndarray:
    """Sample numbers along the stream's sample clock (a gap of k periods advances by k)."""
    if len(stamps) == 0:
        return np.zeros(0, dtype=np.int64)
    steps = np.maximum(1, np.rint(np.diff(stamps) * rate)).astype(np.int64)
    return np.concatenate(([0], np.cumsum(steps)))
