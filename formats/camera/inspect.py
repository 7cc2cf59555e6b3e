"""What ``handle inspect`` says of a camera recording: frames per stream, rate, drops, size."""

from __future__ import annotations

import os
from typing import Any

import numpy as np

from formats.catalog import encoded_stream

from .files import open_camera_reader, sniff
from .mcap_read import FramesMcapReader
from .pairing import pairing_report
from .xml_index import rows


def inspect_frames(path: str | os.PathLike, *, strict: bool = True) -> dict[str, Any]:
    """A JSON-able summary of a camera file (either of the pair)."""
    path = os.fspath(path)
    kind = sniff(path)
    with open_camera_reader(path, strict=strict) as r:
        if isinstance(r, FramesMcapReader):
            per: dict[str, list] = {}
            for f in r.frames():
                per.setdefault(f.stream, []).append(f)
            index = {n: rows(iter(per.get(n, []))) for n in r.header.streams}
        else:
            index = {n: i.rows for n, i in r.index().items()}
        header, footer, events, problems = r.header, r.footer, list(r.events), list(r.problems)
    streams = {n: _stream(n, index[n], header.sensors.get(n, {})) for n in header.streams}
    issues = [f"{n}: {s['missing_frames']} frames dropped ({s['seq_gaps']} gaps in seq)"
              for n, s in streams.items() if s["missing_frames"]]
    names = list(header.streams)
    period = int(1e9 / encoded_stream(names[0]).rate_hz) if names else 0
    fps = header.sensors.get(names[0], {}).get("fps") if names else None
    if fps:
        period = int(1e9 / float(fps))
    pairing = [pairing_report(names[0], index[names[0]]["t_ns"], b, index[b]["t_ns"], period) for b in names[1:]]
    return {
        "file": path, "format": kind, "kind": "frames", "size_bytes": os.path.getsize(path),
        "device": header.device, "header": header.to_dict(), "streams": streams,
        "clock": [], "events": [e.to_dict() for e in events],
        "footer": footer.to_dict() if footer else None,
        "closed": footer.closed if footer else "cut (no footer)", "problems": problems, "issues": issues,
        "pairing": pairing,
    }


def _stream(name: str, idx: np.ndarray, sensor: dict[str, Any]) -> dict[str, Any]:
    n = len(idx)
    t, seq = idx["t_ns"].astype(np.int64), idx["seq"].astype(np.int64)
    span = (int(t[-1]) - int(t[0])) / 1e9 if n > 1 else 0.0
    d = np.diff(seq)
    return {
        "frames": n, "first_t_ns": int(t[0]) if n else None, "last_t_ns": int(t[-1]) if n else None,
        "duration_s": span, "rate_hz": (n - 1) / span if span > 0 else None,
        "nominal_rate_hz": encoded_stream(name).rate_hz, "seq_gaps": int((d > 1).sum()),
        "missing_frames": int((d[d > 1] - 1).sum()), "bytes": int(idx["size"].sum()),
        "mean_frame_bytes": float(idx["size"].mean()) if n else 0.0, **sensor,
    }


def format_frames_report(r: dict[str, Any]) -> str:
    """The text of a camera summary from :func:`inspect_frames`."""
    h = r["header"]
    lines = [f"{r['file']}: camera recording ({r['format']}), {r['size_bytes']:,} bytes",
             f"  device     {r['device']}  ({', '.join(f'{k}={v}' for k, v in h['device_info'].items()) or 'no device info'})",
             f"  ids        client={h['client_id']} session={h['session_id'] or '-'} run={h['run_id'] or '-'} host={h['host']}",
             "  frame streams"]
    for name, s in r["streams"].items():
        rate = f"{s['rate_hz']:.2f} Hz" if s["rate_hz"] else "-"
        size = f"{s.get('width', '?')}x{s.get('height', '?')} {s.get('encoding', '?')}"
        lines.append(f"    {name:<14} {s['frames']:>8,} frames  {s['duration_s']:9.3f} s  {rate:>10} "
                     f"(nominal {s['nominal_rate_hz']:g})  {size}  {s['mean_frame_bytes']:,.0f} B/frame  "
                     f"dropped {s['missing_frames']} ({s['seq_gaps']} gaps)")
    for p in r.get("pairing", []):
        a, b = p["streams"]
        lines.append(f"  pairing    {a} ~ {b}: {p['pairs']} pairs, {p['unpaired']} unpaired"
                     + (f", error {p['error_ms_p50']:.3f} / {p['error_ms_p99']:.3f} / {p['error_ms_max']:.3f} ms "
                        f"(p50/p99/max)" if p["pairs"] else ""))
    f = r["footer"]
    lines.append(f"  closed     {r['closed']}" + (f" ({f['reason']})" if f and f.get("reason") else "")
                 + (f"  driver dropped {f['dropped']}" if f else ""))
    for e in r["events"]:
        lines.append(f"  event      {e['kind']} at {e['t_ns']}: {e['text']}")
    for p in r["problems"]:
        lines.append(f"  problem    {p}")
    for i in r["issues"]:
        lines.append(f"  issue      {i}")
    return "\n".join(lines)
