"""The Device interface every driver implements.

A driver subclasses :class:`Device` and implements the underscore methods
(like python-can's ``BusABC._recv_internal``). The public methods add what all
drivers share: state tracking, timestamping with latency correction, drop
counting from sequence numbers, and reconnecting after the device went away.
"""

from __future__ import annotations

import enum
import time
from abc import ABC, abstractmethod
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any, ClassVar, Generic, TypeVar

import numpy as np

from acq_common.errors import DeviceDisconnected, DeviceError, DeviceOpenError, DeviceOptionError, DeviceRefused
from formats.camera.frames import EncodedFrame
from formats.catalog import check_any_device, default_streams, stream
from formats.frames import Frame
from formats.meta import ClockRecord

from .devclock import ArrivalGate, DeviceClock, device_clock_record

# After a (re)start the fit has seen only the first reads, which a host waking a quiet reader delays
# most: samples are held until the envelope spans this much host time (or for at most WARMUP_HOLD_NS,
# or until a read finds nothing new), then stamped with the fit of what followed them.
WARMUP_NS = 1_000_000_000  # the span at which the drift is first fitted (devclock.MIN_SPAN_NS)
WARMUP_HOLD_NS = 2_000_000_000
FIT_RECORD_NS = 1_000_000_000  # a device-clock record goes to the files this often (host time) while streaming
ARRIVAL_WINDOW = 200  # records over which the mean arrival interval is averaged
FASTER = 0.8  # records arriving this much faster than configured are spread at their own pace
FrameT = TypeVar("FrameT", bound=Frame | EncodedFrame)  # what a driver reads: samples, or a camera's pictures


class DeviceState(str, enum.Enum):
    CLOSED = "closed"
    OPEN = "open"
    STREAMING = "streaming"
    LOST = "lost"  # went away; the driver keeps trying to reopen it


@dataclass
class DeviceStats:
    """Counters a client reports and writes to the footer."""

    frames: dict[str, int] = field(default_factory=dict)
    parse_errors: int = 0
    rejected: dict[str, int] = field(default_factory=dict)  # frames refused, by reason (Device.reject)
    dropped: int = 0
    reconnects: int = 0
    last_error: str = ""


class Device(ABC, Generic[FrameT]):
    """Base of every driver.

    ``port`` is a pyserial URL for serial devices (a real port, a pty path,
    ``loop://``, ``socket://host:port`` ...); CAN and SDK drivers take their
    own options. ``latency_ns`` is subtracted from the read-time clock to
    correct for the device's known transport latency. ``clock`` returns Unix
    nanoseconds (the NTP-disciplined system clock by default). ``clock_scale``
    says how many times as fast as its period the device counts: 1 for any real
    device; a session replayed at ``--speed S`` plays its devices S times as
    fast, and its clients are told so (docs/time.md).
    """

    device: ClassVar[str]
    retry_interval_s: ClassVar[float] = 1.0
    # The ``info`` fields that tell one unit from another of the same kind (serial number,
    # firmware, station map ...): after a reconnect a device that differs in them is refused.
    identity_keys: ClassVar[tuple[str, ...]] = ()
    idle_check_s: ClassVar[float] = 0.5  # how often an open, idle link is checked for an unplug
    # "device": samples are numbered by the device's own counter (a missing one is a jump);
    # "driver": by the driver as they arrive (a missing one leaves no trace in seq)
    seq_source: str = "driver"  # a class's default; a driver whose configuration decides sets its own

    def __init__(
        self,
        *,
        rate_hz: float | None = None,
        latency_ns: int = 0,
        clock: Callable[[], int] = time.time_ns,
        accept_other_device: bool = False, clock_scale: float = 1.0, **options: Any,
    ) -> None:
        check_any_device(self.device)
        if not float(clock_scale) > 0:
            raise DeviceOptionError(f"{self.device}: clock_scale must be positive, not {clock_scale}")
        self.clock_scale = float(clock_scale)
        self.accept_other_device = bool(accept_other_device)
        self.rate_hz = rate_hz
        self.latency_ns = int(latency_ns)
        self.clock = clock
        self.options = options
        self.state = DeviceState.CLOSED
        self.stats = DeviceStats()
        self.streams: list[str] = list(default_streams(self.device))
        self.info: dict[str, str] = {}
        self._last_seq: dict[str, int] = {}
        self._next_retry = 0.0
        self._was_streaming = False
        self._last_stamp = 0
        self._last_read_ns = 0
        self._mean_arrival_ns: float | None = None
        self._arrivals = 0  # records behind the mean arrival interval
        self.events: list[dict[str, Any]] = []  # outages and refusals, taken by the client (pop_events)
        self._identity: dict[str, str] | None = None  # of the first device opened
        self._outage: dict[str, Any] | None = None  # open while the device is away
        self._refused: dict[str, str] | None = None  # the last other device refused
        self._last_frame_ns = 0
        self.devclock = DeviceClock()
        self.gate = ArrivalGate()  # the bound on arrivals since the start (drivers start it)
        self._held: list[FrameT] = []  # frames held while the fit warms up
        self._held_d: dict[int, int] = {}  # their provisional t_ns -> device time
        self._held_since: int | None = None
        self._clock_records: list[ClockRecord] = []
        self._fit_written: tuple[int, int] = (-1, 0)  # (restarts, host time) of the last record

    # -- lifecycle ------------------------------------------------------------
    def open(self) -> None:
        """Open the link and learn the device's identity (``info``, ``streams``)."""
        try:
            self._open()
        except DeviceError:
            raise
        except OSError as exc:
            raise DeviceOpenError(f"{self.device}: cannot open: {exc}") from exc
        try:
            self._check_identity()
        except DeviceRefused:
            self._close_quietly()
            raise
        self.state = DeviceState.OPEN

    def start(self) -> None:
        """Start streaming samples."""
        self._was_streaming = True
        self._start()
        self._last_seq.clear()
        self._last_read_ns, self._mean_arrival_ns, self._arrivals = 0, None, 0
        self._restart_clock("streaming started")
        self.state = DeviceState.STREAMING
        self._was_streaming = True

    def stop(self) -> None:
        """Stop streaming (the link stays open)."""
        if self.state == DeviceState.STREAMING:
            self._stop()
            self.state = DeviceState.OPEN
        self._was_streaming = False

    def close(self) -> None:
        """Stop and release the link. Idempotent."""
        if self.state == DeviceState.CLOSED:
            return
        try:
            if self.state == DeviceState.STREAMING:
                self._stop()
        except DeviceError:
            pass
        finally:
            self._close()
            self.state = DeviceState.CLOSED

    def read(self, timeout: float = 0.1) -> list[FrameT]:
        """Frames that arrived within ``timeout`` seconds (maybe none).

        Never raises for bad bytes (they are counted as parse errors). When the
        device disappears the state becomes LOST and later calls try to reopen
        and restart it every ``retry_interval_s``.
        """
        if self.state == DeviceState.LOST:
            self._try_reconnect()
            if self.state == DeviceState.LOST:
                time.sleep(min(timeout, 0.05))
                return []
        began = time.monotonic()
        try:
            frames = self._read_internal(timeout)
        except DeviceDisconnected as exc:
            self._lose(str(exc))
            return []
        frames = self._warm_up(frames, quiet=not frames and time.monotonic() - began >= timeout)
        if frames:
            if self._outage is not None:
                self._back(frames[0].t_ns)
            self._last_frame_ns = frames[-1].t_ns
        for f in frames:
            self.stats.frames[f.stream] = self.stats.frames.get(f.stream, 0) + 1
        return frames

    def check(self) -> None:
        """An idle link's health check (called every ``idle_check_s`` while open, not streaming).

        A link found gone is closed and the device goes LOST, so it is reopened
        when it is back (idle or not) instead of keeping a dead handle.
        """
        if self.state != DeviceState.OPEN:
            return
        try:
            alive = self._link_alive()
        except (DeviceError, OSError) as exc:
            alive, why = False, str(exc)
        else:
            why = f"{self.device}: the link went away"
        if not alive:
            self._lose(why)

    def fail(self, reason: str) -> None:
        """A command on the link failed (no reply, write error): close it and reopen it later."""
        self._lose(reason)

    def run_starts(self, t_ns: int) -> None:
        """A run's first instant is ``t_ns`` (client clock). A driver whose frames depend on earlier
        ones (a camera encoding H.264) makes the first one from then on decode alone; others ignore it."""

    def pop_events(self) -> list[dict[str, Any]]:
        """Outage events since the last call (``device_lost``, ``device_reconnected``, ``device_refused``)."""
        out, self.events = self.events, []
        return out

    def identity(self) -> dict[str, str]:
        """What this unit says of itself (``info`` restricted to ``identity_keys``)."""
        return {k: str(self.info[k]) for k in self.identity_keys if k in self.info}

    def holding(self) -> bool:
        """Whether frames read are held back while the clock fit warms up (at most WARMUP_HOLD_NS)."""
        return bool(self._held)

    def _restart_clock(self, reason: str) -> None:
        self.devclock.restart(reason)
        self._held_since = None
        self._held_d.clear()

    def _warm_up(self, frames: list[FrameT], quiet: bool) -> list[FrameT]:
        """Hold frames stamped by a fit still warming up; release them re-stamped once it has, or when
        ``quiet`` (a read waited its whole time for nothing; one back early with none is no pause)."""
        if not self._held_d and not self._held:
            return frames
        self._held += frames
        now = self.clock()
        if not quiet and self.devclock.span_ns < WARMUP_NS and now - (self._held_since or now) < WARMUP_HOLD_NS:
            return []
        return self.release_held()

    def release_held(self) -> list[FrameT]:
        """The frames held for the warm-up, stamped with the fit as it is now (also when
        the client shuts down before the warm-up ended: nothing read is dropped)."""
        out, self._held = self._held, []
        d = np.array([self._held_d.get(f.t_ns + self.latency_ns, -1) for f in out], dtype=np.int64)
        known = d >= 0
        if known.any():
            t = self.devclock.remap(d[known]) - self.latency_ns
            for f, ti in zip([f for f, k in zip(out, known.tolist()) if k], t.tolist()):
                f.t_ns = ti
        self._held_d.clear()
        self._held_since = None if self.devclock.span_ns >= WARMUP_NS else -1  # -1: timed out, hold no more
        return out

    def describe(self) -> dict[str, Any]:
        """Driver configuration for the recording header."""
        return {"rate_hz": self.rate_hz, "latency_ns": self.latency_ns,
                "accept_other_device": self.accept_other_device, "seq_source": self.seq_source,
                **({"clock_scale": self.clock_scale} if self.clock_scale != 1.0 else {}), **self.options}

    def nominal_rates(self) -> dict[str, float]:
        """Each stream's nominal rate on the host's clock: the device's own rate times ``clock_scale``
        (a replay at speed S delivers S samples per recorded period)."""
        return {s: rate * self.clock_scale for s, rate in self.device_rates().items()}

    def device_rates(self) -> dict[str, float]:
        """Each stream's rate by the device's clock: the configured one, else the catalog's."""
        return {s: float(self.rate_hz or stream(s).rate_hz) for s in self.streams}

    @property
    def outage(self) -> dict[str, Any] | None:
        """The open outage (the device is away), or None."""
        return None if self._outage is None else dict(self._outage)

    def __enter__(self) -> "Device":
        if self.state == DeviceState.CLOSED:
            self.open()
        return self

    def __exit__(self, *exc: Any) -> None:
        self.close()

    # -- helpers for drivers ------------------------------------------------
    def stamp(self) -> int:
        """Read-time timestamp, corrected for the device's latency."""
        return self.clock() - self.latency_ns

    def device_stamps(self, counters, read_ns: int, period_ns: int) -> list[int]:
        """Instants of samples with device counters ``counters`` (unwrapped, increasing), read together.

        ``read_ns`` is the client clock at the read (``self.clock()``, no latency
        correction), ``period_ns`` the device's sample period: device time is
        counter times period (divided by ``clock_scale``), mapped to the host clock by the device clock's
        envelope fit (docs/time.md), then corrected for the device's latency.
        Without a period (a device polled, not streaming) the samples are
        stamped at the read, spread back as :meth:`spread_stamps` does.
        """
        n = len(counters)
        if period_ns <= 0 or n == 0:
            return self.spread_stamps(n, read_ns - self.latency_ns, period_ns)
        if n == 1 and self.clock_scale == 1.0:  # a slow device's every read: numpy on one element costs more
            d1 = int(counters[0]) * period_ns
            warming = self._warming()
            t1 = self.devclock.map_one(d1, read_ns)
            self._stamped(warming, read_ns, ((t1, d1),))
            return [t1 - self.latency_ns]
        if self.clock_scale == 1.0:
            d = np.asarray(counters, dtype=np.int64) * np.int64(period_ns)
        else:
            d = np.rint(np.asarray(counters, dtype=np.float64) * (period_ns / self.clock_scale)).astype(np.int64)
        warming = self._warming()
        t = self.devclock.map(d, read_ns)
        self._stamped(warming, read_ns, zip(t.tolist(), d.tolist()))
        return (t - self.latency_ns).tolist()

    def _warming(self) -> bool:
        return self.devclock.span_ns < WARMUP_NS and self._held_since != -1

    def _stamped(self, warming: bool, read_ns: int, stamps) -> None:
        """Note a read's ``(t, d)`` stamps: kept to be re-stamped when made by a fit still warming up."""
        if warming:
            if self._held_since is None:
                self._held_since = read_ns
            self._held_d.update(stamps)
        self._note_fit(read_ns)

    def _note_fit(self, now: int) -> None:
        restarts, last = self._fit_written
        due = self.devclock.restarts != restarts or now - last >= FIT_RECORD_NS  # (the fit is made only then)
        if not due or (fit := self.devclock.fit) is None:
            return
        self._fit_written = (fit.restarts, now)
        self._clock_records.append(device_clock_record(self.device, fit, now))

    def take_clock_records(self) -> list[ClockRecord]:
        """Device-clock fit records since the last call (for the recording's files)."""
        out, self._clock_records = self._clock_records, []
        return out

    def spread_stamps(self, n: int, now: int, period_ns: int) -> list[int]:
        """Stamps of ``n`` records read together at ``now``.

        The last gets ``now``; earlier ones are spread back one device period
        apart (they waited in the port), never at or before the previous stamp
        (times only increase). The period is the device's configured one
        (``period_ns``; 0: no spreading), or the records' own mean arrival
        interval once that is known and clearly shorter (below ``FASTER`` times
        the period) — so a device running faster than configured (a replay at
        speed 10, say) is stamped at its real pace. Either way the records are
        kept inside the interval since the previous read: they completed after
        it, or it would have returned them.
        """
        since = now - self._last_read_ns if self._last_read_ns else None
        period = self._arrival_period(n, now, period_ns)
        if since is not None and n > 0 and period > 0:
            period = min(period, since // n)
        out, last = [], self._last_stamp
        for k in range(n):
            last = max(now - (n - 1 - k) * period, last + 1)
            out.append(last)
        self._last_stamp = last
        return out

    def _arrival_period(self, n: int, now: int, period_ns: int) -> int:
        if n <= 0 or period_ns <= 0:
            return period_ns
        if self._last_read_ns:
            per = (now - self._last_read_ns) / n
            weight = min(1.0, n / ARRIVAL_WINDOW)
            mean = self._mean_arrival_ns
            self._mean_arrival_ns = per if mean is None else mean + weight * (per - mean)
            self._arrivals += n
        self._last_read_ns = now
        mean = self._mean_arrival_ns  # None until records have arrived
        if mean is None or self._arrivals < ARRIVAL_WINDOW // 4 or mean > FASTER * period_ns:
            return period_ns  # the usual case: the device keeps its configured pace
        return int(mean)

    def reject(self, reason: str, n: int = 1, detail: str = "") -> None:
        """Count ``n`` frames refused for ``reason`` (a short key, docs/devices.md): input the
        device's protocol cannot produce, so no sample of it (never stored, always reported)."""
        if n > 0:
            self.stats.rejected[reason] = self.stats.rejected.get(reason, 0) + n
            self.stats.last_error = f"{self.device}: frame rejected ({reason})" + (f": {detail}" if detail else "")

    def count_seq(self, stream: str, seq: int) -> None:
        """Count missing sequence numbers as drops (``seq`` must be unwrapped)."""
        last = self._last_seq.get(stream)
        if last is not None and seq > last + 1:
            self.stats.dropped += seq - last - 1
        self._last_seq[stream] = seq

    def frame(self, stream: str, t_ns: int, seq: int, values: np.ndarray, t_read_ns: int | None = None) -> Frame:
        self.count_seq(stream, seq)
        return Frame(stream, t_ns, seq, values, t_read_ns)

    def _lose(self, reason: str) -> None:
        self.stats.last_error = reason
        if self._outage is None:
            streaming = self.state == DeviceState.STREAMING
            # streaming, the outage starts at the last sample that came; idle, now
            since = self._last_frame_ns if streaming and self._last_frame_ns else self.clock()
            self._outage = {"kind": "device_lost", "t_ns": since, "end_ns": None, "text": reason,
                            "streaming": streaming}
            self.events.append(dict(self._outage))
        self.state = DeviceState.LOST
        self._next_retry = time.monotonic() + self.retry_interval_s
        try:
            self._close()
        except (DeviceError, OSError):
            pass

    def _try_reconnect(self) -> None:
        if time.monotonic() < self._next_retry:
            return
        self._next_retry = time.monotonic() + self.retry_interval_s
        try:
            self._open()
            self._check_identity()
            if self._was_streaming:
                self._start()
        except (DeviceError, OSError) as exc:
            self.stats.last_error = str(exc)
            self._close_quietly()
            return
        self._restart_clock("reconnected")
        self.stats.reconnects += 1
        self._refused = None
        self.state = DeviceState.STREAMING if self._was_streaming else DeviceState.OPEN
        if self.state == DeviceState.OPEN:
            self._back(self.clock())  # idle: no sample will mark the end

    def _back(self, t_ns: int) -> None:
        """The device is back: the outage ends at ``t_ns`` (its first sample, or now when idle)."""
        out, self._outage = self._outage, None
        if out is None:
            return
        self.events.append({"kind": "device_reconnected", "t_ns": int(t_ns), "end_ns": None,
                            "text": f"{self.device} back after {(t_ns - out['t_ns']) / 1e9:.3f} s",
                            "lost_at_ns": out["t_ns"]})

    def _close_quietly(self) -> None:
        try:
            self._close()
        except (DeviceError, OSError):
            pass

    def _check_identity(self) -> None:
        """The first unit opened is the one this client records; another one is refused unless accepted."""
        found = self.identity()
        if self._identity is None or not self.identity_keys:
            self._identity = found
            return
        if found == self._identity:
            return
        event = {"t_ns": self.clock(), "end_ns": None, "detail": {"expected": self._identity, "found": found}}
        if self.accept_other_device:
            self.events.append({**event, "kind": "device_replaced",
                                "text": f"{self.device}: another unit answered and was accepted"})
            self._identity = found
            return
        if found != self._refused:
            self._refused = found
            where = self.options.get("port", "")
            self.events.append({**event, "kind": "device_refused",
                                "text": f"{self.device}: a different unit answered on {where} and was refused"})
        text = [", ".join(f"{k}={v}" for k, v in (i or {}).items()) or "no identity" for i in (found, self._identity)]
        raise DeviceRefused(f"{self.device}: a different unit answered ({text[0]}; expected {text[1]}); refused "
                            f"(start the client with --accept-other-device to record it)")

    # -- what a driver implements ------------------------------------------
    @abstractmethod
    def _open(self) -> None:
        """Open the link, query the device, fill ``self.info`` and ``self.streams``."""

    @abstractmethod
    def _start(self) -> None: ...

    @abstractmethod
    def _stop(self) -> None: ...

    @abstractmethod
    def _close(self) -> None: ...

    @abstractmethod
    def _read_internal(self, timeout: float) -> list[FrameT]:
        """Decode what arrives within ``timeout``; raise DeviceDisconnected if the link is gone."""

    def _link_alive(self) -> bool:
        """False (or an OSError) when the open link has gone (default: cannot tell, True)."""
        return True
