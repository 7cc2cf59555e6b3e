"""Put one stream's samples on another stream's timestamps.

The tactile pad and the tracker are recorded by different clients at
different rates; the softness features need them paired sample by sample.
This is only the resampling step: both streams must already be on one
clock (the clients' NTP-disciplined clocks, or the coordinator timebase
after clock alignment).
"""

from __future__ import annotations

import numpy as np

from acq_common.errors import AlignmentError

METHODS = ("linear", "nearest")


def _check_times(t: np.ndarray, what: str) -> np.ndarray:
    t = np.asarray(t, dtype=np.int64).reshape(-1)
    if len(t) == 0:
        raise AlignmentError(f"{what} has no samples")
    if np.any(np.diff(t) < 0):
        raise AlignmentError(f"{what} timestamps are not sorted")
    return t


def resample(t_src: np.ndarray, values: np.ndarray, t_dst: np.ndarray, *, method: str = "linear") -> np.ndarray:
    """Values of a source stream at the destination times.

    ``values`` is (n_src, ...); the result is (n_dst, ...) float64. ``linear``
    interpolates between the two neighbouring samples, ``nearest`` takes the
    closest one. Destination times outside the source span get NaN: nothing
    is extrapolated. Times are int64 nanoseconds; differences are taken
    relative to the first source sample so float64 keeps sub-microsecond
    precision.
    """
    if method not in METHODS:
        raise AlignmentError(f"unknown resampling method {method!r}; use one of {', '.join(METHODS)}")
    ts = _check_times(t_src, "source stream")
    td = np.asarray(t_dst, dtype=np.int64).reshape(-1)
    vals = np.asarray(values, dtype=np.float64)
    if len(vals) != len(ts):
        raise AlignmentError(f"source has {len(ts)} timestamps but {len(vals)} values")
    flat = vals.reshape(len(ts), -1)
    x_src = (ts - ts[0]).astype(np.float64)
    x_dst = (td - ts[0]).astype(np.float64)
    inside = (td >= ts[0]) & (td <= ts[-1])
    out = np.full((len(td), flat.shape[1]), np.nan)
    if method == "nearest":
        j = np.clip(np.searchsorted(x_src, x_dst), 1, max(len(ts) - 1, 1))
        if len(ts) == 1:
            j = np.zeros(len(td), dtype=np.int64)
        else:
            j = np.where(np.abs(x_dst - x_src[j - 1]) <= np.abs(x_src[j] - x_dst), j - 1, j)
        out[inside] = flat[j[inside]]
    else:
        j = np.clip(np.searchsorted(x_src, x_dst, side="right"), 1, max(len(ts) - 1, 1))
        if len(ts) == 1:
            out[inside] = flat[0]
        else:
            x0, x1 = x_src[j - 1], x_src[j]
            span = np.where(x1 > x0, x1 - x0, 1.0)
            w = ((x_dst - x0) / span)[:, None]
            res = flat[j - 1] * (1.0 - w) + flat[j] * w
            out[inside] = res[inside]
    return out.reshape((len(td), *vals.shape[1:]))


def overlap(t_a: np.ndarray, t_b: np.ndarray) -> tuple[int, int]:
    """The common time span [start, end] of two streams, or AlignmentError if none."""
    a, b = _check_times(t_a, "first stream"), _check_times(t_b, "second stream")
    start, end = max(a[0], b[0]), min(a[-1], b[-1])
    if start > end:
        raise AlignmentError("the two streams do not overlap in time")
    return int(start), int(end)
