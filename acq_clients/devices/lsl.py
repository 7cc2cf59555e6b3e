"""Driver of Lab Streaming Layer streams: one inlet per stream matching an LSL predicate.

``handle client lsl --stream "name='EEG' and type='EEG'"`` records every stream the
predicate matches (pylsl's ``resolve_bypred``). A numeric stream with a nominal rate
becomes a source stream ``lsl/<name>`` (formats/source_streams.py): channel count,
format, labels and units from its info, declared in this process and carried in the
recording's header, and its full XML description kept in ``device_info``. A string
stream (LSL's markers) becomes events (kind ``marker``) in both files.

Time (docs/lsl.md): a sample's device time is its LSL timestamp plus the inlet's
``time_correction()`` (the outlet's clock mapped to this host's LSL clock), in ns. The
numeric streams' device time goes through the device-clock fit every driver uses
(devclock.py: offset, drift and error bound to the client clock), so an outlet that
stamps on a clock of its own (a device's crystal) is aligned as the serial devices are.
Markers, too irregular to fit, are mapped through this host's LSL clock (``local_clock``,
read beside the client clock). ``seq`` follows LSL's sample clock: a step of k nominal
periods between two stamps advances it by k, so samples the outlet never sent show as
a gap. An outlet that goes away (its inlet reports the stream lost) is an outage; the
driver resolves the predicate again until a stream with the same layout is back.
"""

from __future__ import annotations

import json
import time
from dataclasses import dataclass
from typing import Any, ClassVar

import numpy as np

from acq_common.errors import DeviceDisconnected, DeviceOpenError, DeviceOptionError, UnknownStreamError
from acq_common.transports import LSL
from formats import source_streams
from formats.catalog import LSL_DEVICE, StreamSpec
from formats.frames import Frame
from formats.meta import SOURCE_MARKER as MARKER

from .base import Device

DEVICE = LSL_DEVICE
RESOLVE_TIMEOUT_S = 2.0  # how long a (re)open waits for the predicate's streams
GATHER_S = 1.0  # at the first open, streams that answer this long after the first are recorded too
CORRECTION_EVERY_S = 5.0  # time_correction() is asked again this often (LSL refreshes it every 5 s)
CORRECTION_TIMEOUT_S = 2.0
MAX_CHUNK = 4096  # samples pulled from one inlet per read
MAX_BUFFER_S = 60  # what an inlet buffers while the client is busy (LSL's max_buflen, seconds)
# pylsl channel format codes -> the dtype a sample is stored in (cf_string = 3 is a markers
# stream); integers are kept as float64, exact up to 2**53 (formats/source_streams.DTYPES)
FORMATS = {1: "float32", 2: "float64", 4: "float64", 5: "float64", 6: "float64", 7: "float64"}
CF_STRING = 3


def import_pylsl():
    """pylsl, or a clear error naming the extra that installs it."""
    try:
        import pylsl
        import pylsl.util
    except ImportError as exc:
        raise DeviceOpenError("lsl: pylsl is not installed (pip install 'handle-acq[lsl]')") from exc
    return pylsl


@dataclass
class _Inlet:
    inlet: Any
    name: str  # the stream's LSL name
    spec: StreamSpec | None  # None: a markers stream
    period_ns: int
    correction_s: float = 0.0
    corrected_at: float = 0.0
    last_d: int | None = None
    seq: int = -1


class LslStreams(Device[Frame]):
    """The LSL streams matching ``stream`` (an LSL XPath predicate, e.g. ``type='EEG'``)."""

    device = DEVICE
    transport = LSL
    seq_source = "device"  # LSL's sample clock numbers the samples (a missing one is a jump)
    identity_keys: ClassVar[tuple[str, ...]] = (source_streams.INFO_KEY,)  # the layouts: another one is refused
    retry_interval_s = 0.5

    def __init__(self, *, stream: str = "", resolve_timeout_s: float = RESOLVE_TIMEOUT_S, **kw: Any) -> None:
        if not str(stream).strip():
            raise DeviceOptionError("lsl: give the streams to record: --stream PREDICATE "
                                    "(an LSL predicate such as \"name='EEG' and type='EEG'\")")
        if kw.get("accept_other_device"):
            raise DeviceOptionError("lsl: --accept-other-device cannot apply: a stream's layout is fixed in the "
                                    "recording's header (restart the client to record another layout)")
        super().__init__(stream=str(stream), **kw)
        self.predicate = str(stream)
        self.resolve_timeout_s = float(resolve_timeout_s)
        self._inlets: list[_Inlet] = []
        self._specs: dict[str, StreamSpec] = {}
        self._opened_once = False
        self._inlets_seen: list[str] = []

    # -- Device ------------------------------------------------------------
    def _open(self) -> None:
        pylsl = import_pylsl()
        wait = self.resolve_timeout_s if not self._opened_once else min(self.resolve_timeout_s, self.retry_interval_s)
        found = self._resolve(pylsl, wait)
        inlets: list[_Inlet] = []
        info: dict[str, Any] = {}
        layout: list[Any] = []
        for i, si in enumerate(sorted(found, key=lambda s: (s.name(), s.source_id(), s.uid()))):
            inlet = pylsl.StreamInlet(si, max_buflen=MAX_BUFFER_S, recover=False)
            try:
                full = inlet.info(self.resolve_timeout_s)
                inlet.open_stream(self.resolve_timeout_s)
            except (pylsl.util.TimeoutError, pylsl.util.LostError) as exc:
                raise DeviceOpenError(f"lsl: stream {si.name()!r} did not answer: {exc}") from exc
            entry = self._entry(inlet, full, i, inlets)
            try:
                self._correction(entry)  # the first estimate takes round trips: before any read waits on it
            except pylsl.util.LostError as exc:
                raise DeviceOpenError(f"lsl: stream {si.name()!r} went away while opening: {exc}") from exc
            inlets.append(entry)
            key = entry.spec.signal if entry.spec else f"{MARKER}:{entry.name}"
            info[f"{key}.xml"] = full.as_xml()
            info[f"{key}.source_id"] = full.source_id()
            info[f"{key}.hostname"] = full.hostname()
            layout.append(source_streams.to_dict(entry.spec) if entry.spec else {"markers": entry.name})
        if self._opened_once:  # what the outlet did not send while away is the outage's, not a drop
            self._last_seq.clear()
        for old in self._inlets:  # reopened: LSL's sample clock goes on numbering where it was
            for e in inlets:
                if e.spec is not None and old.spec is not None and e.spec.name == old.spec.name:
                    e.seq, e.last_d = old.seq, old.last_d
        self._inlets = inlets
        if not self._opened_once:
            self._inlets_seen = [e.name for e in inlets]
        self.info = {"predicate": self.predicate, source_streams.INFO_KEY: json.dumps(layout, sort_keys=True), **info}
        if not self._opened_once:
            self.streams = [e.spec.name for e in inlets if e.spec is not None]
            self._specs = {e.spec.name: e.spec for e in inlets if e.spec is not None}
            self._opened_once = True

    def _resolve(self, pylsl, wait: float) -> list:
        """Every stream the predicate matches: at the first open, all that answer within
        ``GATHER_S`` of the first; at a reopen, as many as were recorded."""
        want = len(self._inlets_seen) if self._opened_once else 1
        try:
            found = pylsl.resolve_bypred(self.predicate, want, wait)
            if found and not self._opened_once:
                found = pylsl.resolve_bypred(self.predicate, 1 << 20, GATHER_S) or found
        except (RuntimeError, ValueError) as exc:
            raise DeviceOpenError(f"lsl: bad stream predicate {self.predicate!r}: {exc}") from exc
        unique = {s.uid(): s for s in found}
        if len(unique) < want or not unique:
            raise DeviceOpenError(f"lsl: {len(unique)} LSL stream(s) match {self.predicate!r} (waited {wait:g} s)")
        return list(unique.values())

    def _entry(self, inlet, full, index: int, before: list[_Inlet]) -> _Inlet:
        fmt, rate = full.channel_format(), float(full.nominal_srate())
        if fmt == CF_STRING:
            return _Inlet(inlet, full.name(), None, 0)
        if fmt not in FORMATS:
            raise DeviceOpenError(f"lsl: stream {full.name()!r} has channel format {fmt}, which is not recorded")
        if rate <= 0:
            raise DeviceOpenError(f"lsl: stream {full.name()!r} is numeric with an irregular rate; only regular "
                                  "numeric streams and string (markers) streams are recorded")
        labels = full.get_channel_labels() or []
        units = [u for u in (full.get_channel_units() or []) if u]
        n = full.channel_count()
        names = [(labels[i] if i < len(labels) and labels[i] else "") for i in range(n)]
        signal = source_streams.safe_signal(full.name())
        if any(e.spec is not None and e.spec.signal == signal for e in before):
            signal = f"{signal}_{index}"
        try:
            spec = source_streams.make_spec(
                DEVICE, signal, dtype=FORMATS[fmt], channels=names, units="; ".join(dict.fromkeys(units)),
                rate_hz=rate, description=f"LSL stream {full.name()!r} of type {full.type()!r} from {full.hostname()}")
        except UnknownStreamError as exc:
            raise DeviceOpenError(f"lsl: stream {full.name()!r}: {exc}") from exc
        period = int(round(1e9 / rate))
        if self._opened_once:  # reopened: the header's layout, or (another layout) undeclared and refused
            known = self._specs.get(spec.name)
            same = known is not None and source_streams.to_dict(known) == source_streams.to_dict(spec)
            return _Inlet(inlet, full.name(), known if same else spec, period)
        return _Inlet(inlet, full.name(), source_streams.declare(spec), period)

    def _start(self) -> None:
        for e in self._inlets:
            e.inlet.flush()

    def _stop(self) -> None:
        pass

    def _close(self) -> None:
        for e in self._inlets:
            try:
                e.inlet.close_stream()
            except Exception:  # noqa: BLE001 - a lost inlet may fail to close; it is dropped anyway
                pass

    def describe(self) -> dict[str, Any]:
        return {**super().describe(), source_streams.CONFIG_KEY: [source_streams.to_dict(s) for s in self._specs.values()]}

    def _read_internal(self, timeout: float) -> list[Frame]:
        pylsl = import_pylsl()
        frames: list[Frame] = []
        numeric = [e for e in self._inlets if e.spec is not None]
        wait_on = numeric[0] if numeric else (self._inlets[0] if self._inlets else None)
        try:
            for e in self._inlets:
                t = timeout if e is wait_on else 0.0
                if e.spec is None:
                    self._markers(pylsl, e, t)
                else:
                    frames += self._samples(pylsl, e, t)
        except pylsl.util.LostError as exc:
            raise DeviceDisconnected(f"lsl: the outlet of {e.name!r} went away: {exc}") from exc
        return frames

    # -- samples and markers ------------------------------------------------
    def _correction(self, e: _Inlet) -> float:
        now = time.monotonic()
        if now - e.corrected_at >= CORRECTION_EVERY_S:
            try:
                e.correction_s = float(e.inlet.time_correction(CORRECTION_TIMEOUT_S))
            except import_pylsl().util.TimeoutError:
                pass  # no answer in time (a busy outlet): the last estimate stays
            e.corrected_at = now
        return e.correction_s

    def _samples(self, pylsl, e: _Inlet, timeout: float) -> list[Frame]:
        spec = e.spec
        assert spec is not None, "a markers stream is read by _markers"
        values, stamps = e.inlet.pull_chunk(timeout=timeout, max_samples=MAX_CHUNK, min_samples=1, as_numpy=True)
        if len(stamps) == 0:
            return []
        read_ns = self.clock()
        d = np.rint((np.asarray(stamps, dtype=np.float64) + self._correction(e)) * 1e9).astype(np.int64)
        seq = self._seq(e, d)
        t = self.device_stamps(d.tolist(), read_ns, 1)
        block = np.asarray(values).astype(spec.dtype, copy=False).reshape(len(d), spec.width)
        return [self.frame(spec.name, ti, si, block[i], read_ns) for i, (ti, si) in enumerate(zip(t, seq))]

    def _seq(self, e: _Inlet, d: np.ndarray) -> list[int]:
        """Sample numbers along LSL's sample clock: k nominal periods between stamps advance it by k (at least 1)."""
        prev = np.concatenate(([d[0] - e.period_ns if e.last_d is None else e.last_d], d[:-1]))
        steps = np.maximum(1, np.rint((d - prev) / e.period_ns)).astype(np.int64)
        out = e.seq + np.cumsum(steps)
        e.seq, e.last_d = int(out[-1]), int(d[-1])
        return out.tolist()

    def _markers(self, pylsl, e: _Inlet, timeout: float) -> None:
        values, stamps = e.inlet.pull_chunk(timeout=timeout, max_samples=MAX_CHUNK, min_samples=1)
        if not stamps:
            return
        now_ns, lsl_now = self.clock(), pylsl.local_clock()
        corr = self._correction(e)
        for v, ts in zip(values, stamps):
            t_ns = now_ns - int(round((lsl_now - (ts + corr)) * 1e9))
            self.events.append({"kind": MARKER, "t_ns": t_ns, "end_ns": None, "text": " ".join(map(str, v)),
                                "detail": {"lsl_stream": e.name, "lsl_time": ts, "time_correction": corr}})
