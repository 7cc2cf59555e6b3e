"""What a recording holds, against what it should hold: gaps, and a run's coverage verdict.

Two parts, shared by the client (which tracks gaps while it writes), the
coordinator (which judges each run) and the importers (which report a file's
gaps):

- :class:`GapTracker` follows one stream a block at a time and finds its
  *gaps*: samples the device numbered but that are missing (a forward jump of
  ``seq``; the missing time is judged on the sample grid, missing x period),
  *seq resets* (``seq`` going backwards or standing still: the device or its
  counter restarted, the time between the samples is lost), and *time gaps*
  (consecutive samples further apart than :data:`TIME_GAP_PERIODS` periods and
  :data:`TIME_GAP_MIN_S`, with an unbroken ``seq``) where ``seq`` is the
  driver's count of what arrived rather than the device's own counter.
- :func:`judge_stream` turns one stream's numbers and the run's scheduled
  start/stop into a verdict, ``complete`` or ``incomplete`` with reasons.

The tolerances (module constants, documented in docs/coordinator.md):

- the first sample may come up to :func:`edge_tolerance_ns` after the start
  (two periods, at least 100 ms), the last that much before the stop;
- the sample count may differ from rate x duration by :data:`COUNT_TOLERANCE`
  (2 %) plus two samples;
- any gap, seq reset, drop, device outage or write error makes the stream
  incomplete, and so does any parse error or frame the driver rejected
  (:func:`fault_reasons`: bytes on the link that were no samples of the device).
"""

from __future__ import annotations

from dataclasses import asdict, dataclass, field
from typing import Any

import numpy as np

COMPLETE = "complete"
INCOMPLETE = "incomplete"
EDGE_PERIODS = 2
EDGE_MIN_NS = 100_000_000
COUNT_TOLERANCE = 0.02
COUNT_SLACK = 2
TIME_GAP_PERIODS = 10
TIME_GAP_MIN_S = 0.25
MAX_LISTED = 200  # gaps listed one by one per stream; the totals count all of them


@dataclass
class Gap:
    """One hole in a stream: after the sample at ``start_ns``, the next came at ``end_ns``."""

    start_ns: int
    end_ns: int
    reason: str  # "missing samples", "seq reset", "time gap"
    missing: int = 0  # samples numbered but absent (seq jump); 0 for resets and time gaps
    lost_ns: int = 0  # time not covered

    def to_dict(self) -> dict[str, Any]:
        return asdict(self)


@dataclass
class GapTracker:
    """Gaps of one stream, found a block at a time (``add``)."""

    period_ns: int = 0  # nominal sample period (0: unknown, no time gaps judged)
    # False when ``seq`` is the device's own counter: an unbroken one means nothing is missing,
    # whatever the stamps say (read-time stamps of a loaded host), so time gaps are not judged.
    judge_time: bool = True
    gaps: list[Gap] = field(default_factory=list)
    n_gaps: int = 0
    missing: int = 0
    seq_resets: int = 0
    time_gaps: int = 0
    lost_ns: int = 0
    _last_t: int | None = None
    _last_seq: int | None = None

    def add(self, t_ns: np.ndarray, seq: np.ndarray) -> None:
        if len(t_ns) == 0:
            return
        t = np.asarray(t_ns, dtype=np.int64)
        s = np.asarray(seq, dtype=np.int64)
        if self._last_t is not None:
            t = np.concatenate([[self._last_t], t])
            s = np.concatenate([[self._last_seq], s])
        self._last_t, self._last_seq = int(t[-1]), int(s[-1])
        if len(t) < 2:
            return
        dseq, dt = np.diff(s), np.diff(t)
        jump = dseq > 1
        reset = dseq < 1
        slow = np.zeros_like(jump)
        if self.period_ns > 0 and self.judge_time:
            slow = (dseq == 1) & (dt > max(TIME_GAP_PERIODS * self.period_ns, int(TIME_GAP_MIN_S * 1e9)))
        for i in np.flatnonzero(jump | reset | slow):
            self._gap(int(t[i]), int(t[i + 1]), int(dseq[i]))

    def _gap(self, start: int, end: int, dseq: int) -> None:
        period = self.period_ns
        if dseq > 1:
            missing = dseq - 1
            lost = missing * period if period else max(0, end - start)
            reason = "missing samples"
            self.missing += missing
        else:
            missing = 0
            lost = max(0, end - start - period)
            if dseq < 1:
                reason = "seq reset"
                self.seq_resets += 1
            else:
                reason = "time gap"
                self.time_gaps += 1
        self.n_gaps += 1
        self.lost_ns += lost
        if len(self.gaps) < MAX_LISTED:
            self.gaps.append(Gap(start, end, reason, missing, lost))

    def to_dict(self) -> dict[str, Any]:
        return {"gaps": self.n_gaps, "missing": self.missing, "seq_resets": self.seq_resets,
                "time_gaps": self.time_gaps, "lost_ns": self.lost_ns,
                "gap_list": [g.to_dict() for g in self.gaps]}


def tracker_for(rate_hz: float | None, seq_source: str = "driver") -> GapTracker:
    """A tracker for a stream of ``rate_hz`` whose ``seq`` is the ``"device"``'s counter or the ``"driver"``'s."""
    return GapTracker(int(1e9 / rate_hz) if rate_hz else 0, judge_time=seq_source != "device")


def edge_tolerance_ns(rate_hz: float | None) -> int:
    """How late the first (early the last) sample may be: two periods, at least 100 ms."""
    period = int(1e9 / rate_hz) if rate_hz else 0
    return max(EDGE_PERIODS * period, EDGE_MIN_NS)


def judge_stream(
    *,
    start_ns: int | None,
    stop_ns: int | None,
    rate_hz: float | None,
    count: int,
    first_ns: int | None,
    last_ns: int | None,
    gaps: dict[str, Any] | None = None,
) -> dict[str, Any]:
    """One stream's verdict; times on one clock (the coordinator's), ``gaps`` from :class:`GapTracker`.

    Returns ``{"verdict": "complete"|"incomplete", "reasons": [...], "expected": n, ...}``.
    """
    reasons: list[str] = []
    out: dict[str, Any] = {"count": count, "rate_hz": rate_hz}
    if start_ns is None or stop_ns is None:
        reasons.append("the run has no scheduled start and stop")
    elif count == 0 or first_ns is None or last_ns is None:
        reasons.append("no samples")
    else:
        tol = edge_tolerance_ns(rate_hz)
        late, early = first_ns - start_ns, stop_ns - last_ns
        out.update(late_first_s=late / 1e9, early_last_s=early / 1e9)
        if late > tol:
            reasons.append(f"late first sample: {late / 1e9:.3f} s after the start")
        if early > tol:
            reasons.append(f"early last sample: {early / 1e9:.3f} s before the stop")
        if rate_hz:
            expected = (stop_ns - start_ns) / 1e9 * rate_hz
            out["expected"] = round(expected)
            if abs(count - expected) > COUNT_TOLERANCE * expected + COUNT_SLACK:
                reasons.append(f"{count} samples where rate x duration gives {expected:.0f} "
                               f"({(count - expected) / expected:+.1%}, beyond ±{COUNT_TOLERANCE:.0%})")
    g = gaps or {}
    if g.get("missing"):
        reasons.append(f"{g['missing']} samples missing in {g['gaps'] - g.get('seq_resets', 0) - g.get('time_gaps', 0)}"
                       f" gap(s)")
    if g.get("seq_resets"):
        reasons.append(f"{g['seq_resets']} seq reset(s)")
    if g.get("time_gaps"):
        reasons.append(f"{g['time_gaps']} time gap(s)")
    if g.get("lost_ns"):
        out["lost_s"] = g["lost_ns"] / 1e9
        reasons.append(f"{g['lost_ns'] / 1e9:.3f} s lost in gaps")
    out["verdict"] = INCOMPLETE if reasons else COMPLETE
    out["reasons"] = reasons
    return out


def judge_client(
    *,
    start_ns: int | None,
    stop_ns: int | None,
    offset_ns: int,
    streams: dict[str, dict[str, Any]],
    dropped: int = 0,
    closed: str = "",
    reason: str = "",
    outages: list[dict[str, Any]] | None = None,
    error: str = "",
    stop_late_ns: int = 0,
    parse_errors: int = 0,
    rejected: dict[str, int] | None = None,
) -> dict[str, Any]:
    """A client's coverage of a run: one verdict per stream, and the client's own reasons.

    ``streams`` maps a stream to ``{count, first_t_ns, last_t_ns, rate_hz, gaps}`` on
    the client clock; ``offset_ns`` (coordinator minus client) maps them onto the
    coordinator clock of ``start_ns``/``stop_ns``. ``outages`` are the device's
    lost/refused events (``t_ns``, ``end_ns``, ``text``). ``stop_late_ns``: how long after
    its instant the client took the stop, when it had written samples from after it by then.
    ``parse_errors`` and ``rejected`` (frames refused, by reason): what the driver threw away.
    """
    per = {}
    for name, s in streams.items():
        first, last = s.get("first_t_ns"), s.get("last_t_ns")
        per[name] = judge_stream(
            start_ns=start_ns, stop_ns=stop_ns, rate_hz=s.get("rate_hz"), count=s.get("count", 0),
            first_ns=None if first is None else first + offset_ns, last_ns=None if last is None else last + offset_ns,
            gaps=s.get("gaps"))
    reasons: list[str] = []
    if error:
        reasons.append(error)
    if closed and closed != "clean":
        reasons.append(f"files closed {closed}" + (f": {reason}" if reason else ""))
    elif not closed and not error:
        reasons.append("files not reported closed")
    if dropped:
        reasons.append(f"{dropped} sample(s) dropped")
    reasons.extend(fault_reasons(parse_errors, rejected))
    lost = [o for o in outages or [] if o.get("kind") == "device_lost"]
    if lost:
        total = sum(o.get("lost_ns") or 0 for o in lost)
        whys = "; ".join(sorted({o.get("text", "") for o in lost}))
        reasons.append(f"{len(lost)} device outage(s), {total / 1e9:.3f} s lost ({whys})")
    refused = [o for o in outages or [] if o.get("kind") == "device_refused"]
    if refused:
        reasons.append(f"a different device answered and was refused ({refused[-1].get('text', '')})")
    if not streams and not error:
        reasons.append("no streams recorded")
    if stop_late_ns:
        reasons.append(f"the stop reached the client {stop_late_ns / 1e9:.3f} s after its instant: samples "
                       "from after it were written by then and are in its files")
    incomplete = reasons or any(v["verdict"] != COMPLETE for v in per.values())
    return {"verdict": INCOMPLETE if incomplete else COMPLETE, "reasons": reasons, "streams": per}


def fault_reasons(parse_errors: int, rejected: dict[str, int] | None) -> list[str]:
    """The words for what a driver threw away: broken input, and frames refused by reason."""
    out = []
    if parse_errors:
        out.append(f"{parse_errors} parse error(s): bytes on the link that were no record of the device")
    rej = {k: int(v) for k, v in (rejected or {}).items() if v}
    if rej:
        whys = ", ".join(f"{k} {n}" for k, n in sorted(rej.items(), key=lambda kv: (-kv[1], kv[0])))
        out.append(f"{sum(rej.values())} frame(s) rejected as none the device sends ({whys})")
    return out


def summary_line(cov: dict[str, Any]) -> str:
    """``complete`` or ``incomplete: reason; stream: reason, ...`` for one client."""
    if cov.get("verdict") == COMPLETE:
        return COMPLETE
    parts = list(cov.get("reasons", []))
    for name, v in (cov.get("streams") or {}).items():
        if v["verdict"] != COMPLETE:
            parts.append(f"{name}: {', '.join(v['reasons'])}")
    return f"{INCOMPLETE}: " + "; ".join(parts)


def client_reasons(cov: dict[str, Any]) -> str:
    """One line of a client's coverage reasons (its own, then each stream's)."""
    parts = list(cov.get("reasons", []))
    parts += [f"{n}: {', '.join(v['reasons'])}" for n, v in (cov.get("streams") or {}).items() if v.get("reasons")]
    return "; ".join(parts)


def run_record_verdict(run: dict[str, Any]) -> tuple[str | None, list[str]]:
    """The coordinator's verdict on a run record of session.json (``complete`` /
    ``incomplete``, None while it has none) and the reasons, one line per client."""
    verdict = run.get("coverage")
    if verdict not in (COMPLETE, INCOMPLETE):
        return None, []
    reasons = []
    for cid, entry in sorted((run.get("clients") or {}).items()):
        cov = entry.get("coverage") if isinstance(entry, dict) else None
        if isinstance(cov, dict) and cov.get("verdict") != COMPLETE:
            reasons.append(f"{cid}: {client_reasons(cov) or cov.get('verdict', INCOMPLETE)}")
    return verdict, reasons
