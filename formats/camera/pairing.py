"""Frames of two streams of one camera recording paired by time (a stereo pair, colour and depth).

Each frame of the first stream is paired with the frame of the second whose ``t_ns`` is
nearest; a pair further apart than half a frame period is no pair (that frame's partner
was dropped). The pairing error is the time between a pair's frames: near 0 for cameras
triggered together, up to half a period for free-running ones.
"""

from __future__ import annotations

import numpy as np


def pair(t_a: np.ndarray, t_b: np.ndarray, period_ns: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """``(index in a, index in b, t_b - t_a)`` of the pairs of two increasing time arrays."""
    t_a, t_b = np.asarray(t_a, np.int64), np.asarray(t_b, np.int64)
    if not len(t_a) or not len(t_b):
        empty = np.zeros(0, np.int64)
        return empty, empty, empty
    right = np.clip(np.searchsorted(t_b, t_a), 1, len(t_b) - 1) if len(t_b) > 1 else np.zeros(len(t_a), np.int64)
    left = np.maximum(right - 1, 0)
    nearest = np.where(np.abs(t_b[left] - t_a) <= np.abs(t_b[right] - t_a), left, right)
    diff = t_b[nearest] - t_a
    ok = np.abs(diff) <= period_ns // 2
    return np.flatnonzero(ok), nearest[ok], diff[ok]


def pairing_report(name_a: str, t_a: np.ndarray, name_b: str, t_b: np.ndarray, period_ns: int) -> dict:
    """What ``handle inspect`` says of two streams' pairing (error in ms)."""
    ia, _, diff = pair(t_a, t_b, period_ns)
    err = np.abs(diff) / 1e6
    stats = np.percentile(err, [50, 99, 100]).tolist() if len(err) else [None] * 3
    return {"streams": [name_a, name_b], "pairs": len(ia), "unpaired": int(len(t_a) - len(ia)),
            "error_ms_p50": stats[0], "error_ms_p99": stats[1], "error_ms_max": stats[2],
            "mean_offset_ms": float(diff.mean() / 1e6) if len(diff) else None}
