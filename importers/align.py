"""Map every stream of a recording onto the coordinator's timebase.

Each client writes NTP-style offset estimates to the coordinator into its
files (``ClockRecord`` kind ``"offset"``: client time ``t_ns``, ``offset_ns`` =
coordinator minus client clock, ``error_ns`` bound). Like XDF/pyxdf's clock
synchronisation, a straight line ``offset(t) = a + b (t - t_ref)`` (offset and
drift) is fitted to those estimates robustly — iteratively reweighted least
squares with Huber weights on residuals scaled by their error bounds — and
then applied to every sample: ``t_coord = t + offset(t)``.

Estimates the client refused during a run (``fields.applied`` false: an offset
jump, see docs/security.md) are left out. One estimate gives a constant offset;
none raises :class:`AlignmentError`
(or, with ``missing="keep"``, leaves times unchanged and says so).
"""

from __future__ import annotations

import copy
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

from acq_common.errors import AlignmentError
from formats.meta import ClockRecord
from formats.recording import Recording, StreamData

HUBER_K = 1.5
MIN_ERROR_NS = 50_000  # floor on a probe's error bound: loopback bounds can be ~0, which would dominate the fit


@dataclass(frozen=True)
class OffsetFit:
    """``offset(t) = offset_ns + drift * (t - t_ref_ns)``, in nanoseconds."""

    offset_ns: float
    drift: float  # dimensionless (1e-6 = 1 ppm)
    t_ref_ns: int
    n_used: int
    n_rejected: int
    residual_rms_ns: float

    @property
    def drift_ppm(self) -> float:
        return self.drift * 1e6

    def offset_at(self, t_ns: np.ndarray | int) -> np.ndarray:
        dt = np.asarray(t_ns, dtype=np.int64) - self.t_ref_ns
        return self.offset_ns + self.drift * dt.astype(np.float64)

    def to_coordinator(self, t_ns: np.ndarray) -> np.ndarray:
        """Client timestamps (int64 ns) mapped to coordinator time (int64 ns)."""
        t = np.asarray(t_ns, dtype=np.int64)
        return t + np.rint(self.offset_at(t)).astype(np.int64)


def offset_records(records: Sequence[ClockRecord]) -> list[ClockRecord]:
    """The offset estimates to fit: not those the client flagged as a jump and did not apply."""
    return [r for r in records if r.kind == "offset" and r.offset_ns is not None
            and (r.fields or {}).get("applied", True) is not False]


def fit_clock(records: Sequence[ClockRecord], *, iterations: int = 10) -> OffsetFit:
    """Robust offset + drift fit over the offset estimates in ``records``."""
    recs = offset_records(records)
    if not recs:
        raise AlignmentError("no clock offset records to align with")
    t = np.array([r.t_ns for r in recs], dtype=np.int64)
    y = np.array([r.offset_ns for r in recs], dtype=np.float64)
    err = np.array([max(r.error_ns or 0, MIN_ERROR_NS) for r in recs], dtype=np.float64)
    t_ref = int(t[len(t) // 2])
    x = (t - t_ref).astype(np.float64)
    if len(recs) == 1 or np.ptp(x) == 0:
        return OffsetFit(float(np.average(y, weights=1 / err**2)), 0.0, t_ref, len(recs), 0, 0.0)
    w = 1.0 / err**2
    coef = _weighted_line(x, y, w)
    for _ in range(iterations):
        r = (y - (coef[0] + coef[1] * x)) / err
        scale = max(1.4826 * np.median(np.abs(r - np.median(r))), 1.0)
        u = np.abs(r) / (HUBER_K * scale)
        huber = np.where(u <= 1, 1.0, 1.0 / np.maximum(u, 1e-12))
        new = _weighted_line(x, y, w * huber)
        if np.allclose(new, coef, rtol=0, atol=1e-3):
            coef = new
            break
        coef = new
    resid = y - (coef[0] + coef[1] * x)
    rejected = int(np.sum(np.abs(resid) > 3 * HUBER_K * np.maximum(err, 1.4826 * np.median(np.abs(resid)))))
    return OffsetFit(float(coef[0]), float(coef[1]), t_ref, len(recs) - rejected, rejected, float(np.sqrt(np.mean(resid**2))))


def _weighted_line(x: np.ndarray, y: np.ndarray, w: np.ndarray) -> np.ndarray:
    sw = np.sqrt(w)
    a = np.stack([np.ones_like(x), x], axis=1) * sw[:, None]
    coef, *_ = np.linalg.lstsq(a, y * sw, rcond=None)
    return coef


def align_recording(recording: Recording, *, missing: str = "raise") -> Recording:
    """A copy of ``recording`` with every stream's ``t_ns`` on the coordinator timebase.

    The fit is kept as ``aligned.clock_fit``. ``missing="keep"`` leaves the
    times of a recording without offset records unchanged (noted in
    ``problems``) instead of raising.
    """
    try:
        fit = fit_clock(recording.clock)
    except AlignmentError as exc:
        if missing != "keep":
            raise AlignmentError(f"{recording.path}: {exc}") from None
        out = copy.copy(recording)
        out.problems = [*recording.problems, f"not aligned: {exc}"]
        out.clock_fit = None
        return out
    out = copy.copy(recording)
    out.streams = {
        name: StreamData(s.name, fit.to_coordinator(s.t_ns), s.seq, s.values, fit.to_coordinator(s.read_ns))
        for name, s in recording.streams.items()
    }
    out.clock_fit = fit
    return out


def align_all(recordings: Sequence[Recording], *, missing: str = "raise") -> list[Recording]:
    """Align several recordings (e.g. every client of a run) onto the coordinator timebase."""
    return [align_recording(r, missing=missing) for r in recordings]
