"""What ``handle replay --check`` finds: one :class:`StreamCheck` per replayed stream, the
relative-timing rule every stream is judged by (:func:`timing_check`), and the table
(:func:`format_checks`). The checks themselves are :func:`replay.session_replay.compare_stream`
(samples) and :func:`replay.frames_check.compare_frames` (a camera's frames)."""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

import numpy as np

TIMING_TOLERANCE_MS = 2.0  # the 99th percentile of a replayed stream's relative timing error


@dataclass
class StreamCheck:
    """One replayed stream against its original (or, with ``pairing``, how two camera streams'
    frames pair: the original's and the replay's ``pairing_report``, formats/camera/pairing.py)."""

    run: int
    client: str
    stream: str
    original: int
    replayed: int
    values_equal: bool
    timing_max_ms: float | None
    timing_p99_ms: float | None
    problems: list[str] = field(default_factory=list)
    read_max_ms: float | None = None  # the same comparison of the read times (informative)
    read_p99_ms: float | None = None
    recorded_p99_ms: float | None = None  # the original's t_ns against its device clock (informative)
    pairing: tuple[dict[str, Any], dict[str, Any]] | None = None  # (original's, replay's) report of a stream pair

    @property
    def ok(self) -> bool:
        return not self.problems


def missing_stream(run: int, cid: str, name: str, recorded: int) -> StreamCheck:
    """The check of a recorded stream the replay does not hold."""
    return StreamCheck(run, cid, name, recorded, 0, False, None, None, [f"{cid} {name}: stream missing in replay"])


def count_problems(cid: str, name: str, recorded: int, replayed: int, what: str) -> list[str]:
    """A problem if the replay holds another number of ``what`` (samples, frames) than the original."""
    return [] if recorded == replayed else [f"{cid} {name}: {recorded} {what} recorded, {replayed} replayed"]


def timing_check(cid: str, name: str, ref: np.ndarray, new: np.ndarray,
                 speed: float) -> tuple[float | None, float | None, list[str]]:
    """The relative timing of replayed times ``new`` against the original's ``ref`` (as many):
    its maximum and 99th percentile in ms (None: under two samples), and the problem when the
    99th percentile is over ``TIMING_TOLERANCE_MS``."""
    if len(new) < 2:
        return None, None, []
    err = relative_timing_error_ms(ref, new, speed)
    tmax, tp99 = float(err.max()), float(np.percentile(err, 99))
    if tp99 <= TIMING_TOLERANCE_MS:
        return tmax, tp99, []
    worst = int(np.argmax(err))
    at_s = (new[worst] - new[0]) / 1e9
    return tmax, tp99, [f"{cid} {name}: relative timing off by {tp99:.2f} ms for 1 % of samples "
                        f"(max {tmax:.2f} ms at {at_s:.2f} s into the replayed stream, "
                        f"{int(np.count_nonzero(err > TIMING_TOLERANCE_MS))} samples over; "
                        f"limit {TIMING_TOLERANCE_MS:g} ms)"]


def relative_timing_error_ms(orig: np.ndarray, new: np.ndarray, speed: float) -> np.ndarray:
    """|replayed - original / speed| of each sample's time since the first, in ms, up to one
    constant shift (the median difference: one late first sample must not offset the rest)."""
    diff = (new - new[0]).astype(np.float64) - (orig - orig[0]) / speed
    return np.abs(diff - np.median(diff)) / 1e6


def format_checks(checks: list[StreamCheck]) -> str:
    head = (f"{'run':>3}  {'client':<12} {'stream':<28} {'orig':>7} {'replay':>7} {'values':>7} {'dt max ms':>9} "
            f"{'p99 ms':>7} {'read max':>9} {'read p99':>8} {'rec p99':>8}")
    lines = [head, "-" * len(head)]
    for c in checks:
        tm = f"{c.timing_max_ms:9.3f}" if c.timing_max_ms is not None else f"{'-':>9}"
        tp = f"{c.timing_p99_ms:7.3f}" if c.timing_p99_ms is not None else f"{'-':>7}"
        rm = f"{c.read_max_ms:9.3f}" if c.read_max_ms is not None else f"{'-':>9}"
        rp = f"{c.read_p99_ms:8.3f}" if c.read_p99_ms is not None else f"{'-':>8}"
        op = f"{c.recorded_p99_ms:8.3f}" if c.recorded_p99_ms is not None else f"{'-':>8}"
        lines.append(f"{c.run:>3}  {c.client:<12} {c.stream:<28} {c.original:>7} {c.replayed:>7} "
                     f"{'same' if c.values_equal else 'DIFF':>7} {tm} {tp} {rm} {rp} {op}")
    lines += [f"pairing {c.run} {c.client} {c.stream}: original {_pairing(c.pairing[0])}; replayed {_pairing(c.pairing[1])}"
              for c in checks if c.pairing is not None]
    return "\n".join(lines)


def _pairing(p: dict[str, Any]) -> str:
    """A pairing report in words (error p50/p99/max in ms)."""
    if not p["pairs"]:
        return f"no pairs, {p['unpaired']} unpaired"
    return (f"{p['pairs']} pairs, {p['unpaired']} unpaired, error {p['error_ms_p50']:.3f} / {p['error_ms_p99']:.3f} / "
            f"{p['error_ms_max']:.3f} ms (p50/p99/max)")
