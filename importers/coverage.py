"""What a loaded recording holds against what it should: its gaps and its problems.

``gaps(rec)`` lists every stream's holes (missing samples on the seq grid,
seq resets, time gaps; :class:`formats.coverage.Gap`), ``issues(rec)`` the
file's problems in words (gaps, drops the driver counted, parse errors and
frames it rejected, a close that was not clean, damage a lenient read
skipped, device outages recorded as events).
``handle inspect`` reports the same from a streaming read.
"""

from __future__ import annotations

from formats.catalog import stream
from formats.coverage import Gap, GapTracker, fault_reasons, tracker_for
from formats.meta import OUTAGE_KINDS as _OUTAGES
from formats.meta import SEQ_RESET, TIME_JUMP
from formats.recording import Recording

OUTAGE_KINDS = (*_OUTAGES, SEQ_RESET, TIME_JUMP)  # the events that mean a file does not hold its whole run


def stream_gaps(name: str, t_ns, seq, header=None) -> GapTracker:
    """The gaps of one stream; ``header`` says its rate and who numbers its samples (``config.seq_source``)."""
    tracker = tracker_for(*_timing(name, header))
    tracker.add(t_ns, seq)
    return tracker


def _timing(name: str, header) -> tuple[float, str]:
    config = getattr(header, "config", None) or {}
    rate = config.get("rate_hz") if isinstance(config.get("rate_hz"), (int, float)) else None
    return float(rate or stream(name).rate_hz), str(config.get("seq_source", "driver"))


def tracker_of(name: str, header) -> GapTracker:
    """An empty tracker for stream ``name`` of a file with ``header`` (fed a block at a time)."""
    return tracker_for(*_timing(name, header))


def gaps(rec: Recording) -> dict[str, list[Gap]]:
    """Every stream's gaps (the first :data:`formats.coverage.MAX_LISTED` of each)."""
    return {name: stream_gaps(name, s.t_ns, s.seq, rec.header).gaps for name, s in rec.streams.items()}


def issues(rec: Recording) -> list[str]:
    """The file's problems, in words; empty when it shows none."""
    out: list[str] = []
    for name, s in rec.streams.items():
        g = stream_gaps(name, s.t_ns, s.seq, rec.header)
        out.extend(gap_issues(name, g, len(s)))
    out.extend(footer_issues(rec.footer))
    for ev in rec.events:
        if ev.kind in OUTAGE_KINDS:
            end = "never came back" if ev.end_ns is None else f"{(ev.end_ns - ev.t_ns) / 1e9:.3f} s"
            out.append(f"{ev.kind} at {ev.t_ns} ({end}): {ev.text}")
    out.extend(f"damaged: {p}" for p in rec.problems)
    return out


def gap_issues(name: str, g: GapTracker, samples: int) -> list[str]:
    if samples == 0:
        return [f"{name}: no samples"]
    out = []
    if g.missing:
        out.append(f"{name}: {g.missing} samples missing")
    if g.seq_resets:
        out.append(f"{name}: {g.seq_resets} seq reset(s)")
    if g.time_gaps:
        out.append(f"{name}: {g.time_gaps} time gap(s)")
    if g.lost_ns:
        out.append(f"{name}: {g.lost_ns / 1e9:.3f} s lost in {g.n_gaps} gap(s)")
    return out


def footer_issues(footer) -> list[str]:
    if footer is None:
        return ["no footer: the file did not close (crash, kill, or still being written)"]
    out = []
    if footer.closed != "clean":
        out.append(f"closed {footer.closed}" + (f": {footer.reason}" if footer.reason else ""))
    if footer.dropped:
        out.append(f"the driver dropped {footer.dropped} sample(s)")
    out.extend(fault_reasons(footer.parse_errors, footer.rejected))
    return out
