"""Synthetic recordings of any catalog device, for demos, tests and benchmarks.

Values come from :class:`acq_synthetic.signals.SignalSource`; sample ``k`` of a
stream is taken at ``k / rate`` seconds after the start and stamped
``start_ns + k / rate`` (rounded to the nanosecond), with ``seq = k``. So a
synthetic file can always be checked against the source that made it.

Two ways to produce one:

- :func:`synth_blocks` / :func:`write_synthetic`: as fast as the writer takes
  it, a block of ``block_s`` seconds at a time;
- :func:`record_realtime`: paced at the device rate with wall-clock stamps,
  one write per due sample, like a live acquisition client.
"""

from __future__ import annotations

import math
import os
import signal
import sys
import time
from collections.abc import Callable, Iterator
from dataclasses import dataclass
from typing import TypedDict, Unpack

import numpy as np

from acq_common.errors import FormatError
from formats import open_writer
from formats.catalog import DEFAULT_STREAMS, check_device, stream
from formats.frames import FrameBlock
from formats.meta import ClockRecord, Header

from .signals import SignalSource

CLOCK_PERIOD_S = 5.0  # one coordinator offset probe every this many seconds of data


class HeaderIds(TypedDict, total=False):
    """The ids of a recording's header besides its client's."""

    session_id: str
    run_id: str


def synth_header(device: str, *, rate_hz: float | None = None, seed: int = 0, client_id: str = "",
                 streams: list[str] | None = None, **ids: Unpack[HeaderIds]) -> Header:
    """A header for a synthetic recording of ``device`` (default streams)."""
    check_device(device)
    names = list(streams or DEFAULT_STREAMS[device])
    return Header(
        device=device,
        streams=names,
        client_id=client_id or f"synth-{device}",
        device_info={"model": "synthetic", "source": "acq_synthetic.signals.SignalSource"},
        config={"synthetic": True, "seed": seed, "rate_hz": rate_hz or stream(names[0]).rate_hz},
        **ids,
    )


def stream_rates(header: Header, rate_hz: float | None = None) -> dict[str, float]:
    """Sample rate of every stream of ``header``: ``rate_hz`` or the catalog's nominal rate."""
    return {name: float(rate_hz or stream(name).rate_hz) for name in header.streams}


def sample_stamps(start_ns: int, rate_hz: float, first: int, count: int) -> np.ndarray:
    """``t_ns`` of samples ``first .. first+count-1``."""
    k = np.arange(first, first + count, dtype=np.int64)
    return start_ns + np.rint(k * (1e9 / rate_hz)).astype(np.int64)


@dataclass
class _StreamClock:
    name: str
    rate_hz: float
    done: int = 0

    def due(self, elapsed_s: float, total: int) -> int:
        """Samples whose time has come by ``elapsed_s`` (sample 0 is due at once)."""
        return min(total, math.floor(elapsed_s * self.rate_hz) + 1)


class SyntheticDevice:
    """Produces the samples of one synthetic device, stream by stream."""

    def __init__(self, header: Header, *, rate_hz: float | None = None, seed: int = 0,
                 start_ns: int | None = None) -> None:
        self.header = header
        self.source = SignalSource(header.device, seed=seed)
        self.start_ns = time.time_ns() if start_ns is None else int(start_ns)
        self.rates = stream_rates(header, rate_hz)
        self.clock_skew_ns = 0  # the client clock ahead of the coordinator by this: offset probes measure minus it
        self._rng = np.random.default_rng(seed)

    def block(self, name: str, first: int, count: int) -> FrameBlock:
        """Samples ``first .. first+count-1`` of stream ``name``."""
        rate = self.rates[name]
        k = np.arange(first, first + count, dtype=np.int64)
        values = self.source.block(name, k / rate)
        return FrameBlock(name, sample_stamps(self.start_ns, rate, first, count), k, values)

    def totals(self, seconds: float) -> dict[str, int]:
        return {name: max(0, math.ceil(seconds * rate - 1e-9)) for name, rate in self.rates.items()}

    def clock_records(self, t_ns: int, phase: str) -> list[ClockRecord]:
        """Plausible clock records: NTP status at prepare and stop, and a
        coordinator offset probe at every phase."""
        out = []
        if phase in ("prepare", "stop"):
            out.append(ClockRecord(kind="ntp", t_ns=t_ns, phase=phase, offset_ns=int(self._rng.normal(0, 2e5)),
                                   delay_ns=int(self._rng.uniform(2e5, 8e5)),
                                   fields={"server": "synthetic", "stratum": 2, "leap": 0, "synchronised": True}))
        delay = int(self._rng.uniform(3e5, 1.2e6))
        out.append(ClockRecord(kind="offset", t_ns=t_ns, phase=phase,
                               offset_ns=int(self._rng.normal(0, 5e5)) - self.clock_skew_ns,
                               delay_ns=delay, error_ns=delay // 2, fields={"burst": 8}))
        return out


def synth_blocks(device: SyntheticDevice, seconds: float, *, block_s: float = 0.1) -> Iterator[FrameBlock | ClockRecord]:
    """Blocks of ``block_s`` seconds of every stream in turn, with clock records
    interleaved (at prepare, every :data:`CLOCK_PERIOD_S`, at stop)."""
    totals = device.totals(seconds)
    clocks = [_StreamClock(n, r) for n, r in device.rates.items()]
    yield from device.clock_records(device.start_ns, "prepare")
    steps = max(1, math.ceil(seconds / block_s))
    next_probe = CLOCK_PERIOD_S
    for step in range(1, steps + 1):
        edge = min(seconds, step * block_s)
        for c in clocks:
            upto = min(totals[c.name], math.ceil(edge * c.rate_hz - 1e-9))
            if upto > c.done:
                yield device.block(c.name, c.done, upto - c.done)
                c.done = upto
        if edge >= next_probe and edge < seconds:
            yield from device.clock_records(device.start_ns + int(edge * 1e9), "run")
            next_probe += CLOCK_PERIOD_S
    yield from device.clock_records(device.start_ns + int(seconds * 1e9), "stop")


def write_synthetic(writer, device: SyntheticDevice, seconds: float, *, block_s: float = 0.1,
                    progress: Callable[[int], None] | None = None) -> int:
    """Write ``seconds`` of ``device`` to an open writer as fast as it goes; returns samples written.
    The writer is left open (the caller closes it)."""
    written = 0
    for item in synth_blocks(device, seconds, block_s=block_s):
        if isinstance(item, ClockRecord):
            writer.add_clock(item)
            continue
        writer.write_block(item)
        written += len(item)
        if progress:
            progress(len(item))
    return written


def record_realtime(writer, device: SyntheticDevice, seconds: float, *,
                    status: Callable[[float, int], None] | None = None,
                    status_every_s: float = 1.0) -> int:
    """Produce and write samples as their time comes, stamped on the wall clock.

    Sample ``k`` is written once ``k / rate`` seconds have passed since the
    start (monotonic clock), stamped ``start_ns + k / rate`` where ``start_ns``
    is the wall clock at the start. Durability is the writer's own flush
    guarantee, as for a live client. ``status(elapsed_s, samples)`` is called
    about every ``status_every_s``. Returns samples written; the writer is left
    open. ``seconds <= 0`` records until interrupted.
    """
    forever = seconds <= 0
    totals = device.totals(seconds) if not forever else {n: 2**62 for n in device.rates}
    clocks = [_StreamClock(n, r) for n, r in device.rates.items()]
    t0 = time.monotonic()
    device.start_ns = time.time_ns()
    _add_clocks(writer, device.clock_records(device.start_ns, "prepare"))
    written, next_status, next_probe = 0, 0.0, CLOCK_PERIOD_S
    while True:
        elapsed = time.monotonic() - t0
        for c in clocks:
            due = c.due(elapsed, totals[c.name])
            if due > c.done:
                writer.write_block(device.block(c.name, c.done, due - c.done))
                written += due - c.done
                c.done = due
        if elapsed >= next_probe:
            _add_clocks(writer, device.clock_records(time.time_ns(), "run"))
            next_probe += CLOCK_PERIOD_S
        if status and elapsed >= next_status:
            status(elapsed, written)
            next_status += status_every_s
        if not forever and all(c.done >= totals[c.name] for c in clocks):
            break
        wait = min((c.done / c.rate_hz) for c in clocks) - (time.monotonic() - t0)
        if wait > 0:
            time.sleep(wait)  # pacing to the device rate, not synchronisation
    _add_clocks(writer, device.clock_records(time.time_ns(), "stop"))
    return written


def _add_clocks(writer, records: list[ClockRecord]) -> None:
    for record in records:
        writer.add_clock(record)


def synthesize(device: str, out: str, *, seconds: float, rate_hz: float | None = None, seed: int = 0,
               realtime: bool = False, client_id: str = "", force: bool = False,
               progress: bool | None = None, status_out=None) -> int:
    """Write a synthetic recording of ``device`` to ``out`` (format by suffix); returns samples.

    ``realtime`` paces it at the device rate (see :func:`record_realtime`),
    printing one status line a second to ``status_out`` (default stdout).
    Ctrl-C or SIGTERM stops it and closes the file ``closed="aborted"``.
    """
    if os.path.exists(out) and not force:
        raise FormatError(f"{out}: already exists (use --force to replace it)")
    header = synth_header(device, rate_hz=rate_hz, seed=seed, client_id=client_id)
    dev = SyntheticDevice(header, rate_hz=rate_hz, seed=seed)
    status_out = status_out or sys.stdout
    writer = open_writer(out, header)
    old_term = signal.signal(signal.SIGTERM, _raise_interrupt) if realtime else None
    try:
        if realtime:
            rates = ", ".join(f"{n} {r:g} Hz" for n, r in dev.rates.items())
            print(f"recording synthetic {device} to {out} ({rates}); Ctrl-C stops", file=status_out, flush=True)
            n = record_realtime(writer, dev, seconds, status=lambda e, k: print(
                f"{e:8.1f} s {k:10d} samples", file=status_out, flush=True))
        else:
            n = _write_with_bar(writer, dev, seconds, out, progress)
    except KeyboardInterrupt:
        writer.close(closed="aborted", reason="interrupted")
        raise
    except BaseException as exc:
        writer.close(closed="error", reason=f"{type(exc).__name__}: {exc}")
        raise
    finally:
        if old_term is not None:
            signal.signal(signal.SIGTERM, old_term)
    writer.close()
    return n


def _raise_interrupt(signum, frame) -> None:
    raise KeyboardInterrupt


def _write_with_bar(writer, dev: SyntheticDevice, seconds: float, out: str, progress: bool | None) -> int:
    total = sum(dev.totals(seconds).values())
    if progress is None:
        progress = total >= 200_000 and sys.stderr.isatty()
    if not progress:
        return write_synthetic(writer, dev, seconds)
    from tqdm import tqdm

    with tqdm(total=total, unit="sample", unit_scale=True, file=sys.stderr, desc=os.path.basename(out), leave=False) as bar:
        return write_synthetic(writer, dev, seconds, progress=bar.update)
