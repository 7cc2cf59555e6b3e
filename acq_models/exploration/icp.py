"""pi_obj: the path matched to shape templates by rigid 2-D ICP (eqs 7.5-7.9).

Point-to-point ICP after Zhang (1994), the path fixed and the template moved:
each iteration pairs every path point with its nearest template point and
applies the Kabsch/SVD rigid fit (its closed form in 2-D) (rotation and translation, no scale). It
starts from aligned centroids at 0, 90, 180 and 270 degrees (run together as
one batch) and keeps the best; it stops after ``max_iter`` iterations or when
no start's RMS changes by more than ``tol``. The error is L = min(1, RMS / rho).

Confidence (eq 7.9, read as the text means it): P(l^i | R = Shape_i) =
Beta(l^i; 1, 4.5) and uniform for the other shapes, so with a uniform prior
P(R = j | l) ∝ Beta(l^j; 1, 4.5) ∝ (1 - l^j)^3.5.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from dataclasses import dataclass

import numpy as np

from acq_common.errors import ModelError

from ..stats import log_normalise
from .beta import beta_logpdf

ICP_MAX_ITER = 30
ICP_TOL = 1e-6
ICP_RHO_CM = 10.0  # RMS that counts as a complete mismatch (stand-in: not printed)
START_ANGLES_DEG = (0.0, 90.0, 180.0, 270.0)
L_BETA = (1.0, 4.5)
MIN_PATH_POINTS = 5


def rotation(theta: np.ndarray) -> np.ndarray:
    """(..., 2, 2) rotation matrices of angles ``theta`` (radians)."""
    c, s = np.cos(theta), np.sin(theta)
    return np.stack([np.stack([c, -s], -1), np.stack([s, c], -1)], -2)


@dataclass(frozen=True)
class IcpResult:
    """The best start's transform x -> R x + t of the template, its RMS, and every iteration's RMS."""

    R: np.ndarray
    t: np.ndarray
    rms: float
    history: np.ndarray  # RMS of the kept start before each fit, then after the last

    def apply(self, points: np.ndarray) -> np.ndarray:
        return points @ self.R.T + self.t


def _nearest(path: np.ndarray, moved: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """For each problem b and path point: index of the nearest moved template point and the squared distance."""
    d2 = (path * path).sum(-1)[None, :, None] + (moved * moved).sum(-1)[:, None, :] - 2.0 * path @ moved.transpose(0, 2, 1)
    j = np.argmin(d2, axis=2)
    return j, np.maximum(np.take_along_axis(d2, j[..., None], axis=2)[..., 0], 0.0)


def _kabsch(src: np.ndarray, dst: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Batched rigid fit dst ≈ R src + t of (B, n, 2) pairs onto (n, 2); in 2-D the SVD solution has a closed form."""
    cs, cd = src.mean(axis=1), dst.mean(axis=0)
    s = src - cs[:, None]
    d = dst - cd
    theta = np.arctan2((s[..., 0] * d[:, 1] - s[..., 1] * d[:, 0]).sum(1), (s * d).sum((1, 2)))
    r = rotation(theta)
    return r, cd - np.einsum("bij,bj->bi", r, cs)


def _check(path: np.ndarray, template: np.ndarray) -> None:
    if path.ndim != 2 or path.shape[1] != 2 or len(path) < 1 or template.ndim != 2 or template.shape[1] != 2 or len(template) < 3:
        raise ModelError("ICP needs a path (n, 2) and templates of at least 3 points (m, 2)")


def icp_many(path: np.ndarray, templates: Sequence[np.ndarray], *, angles_deg=START_ANGLES_DEG, max_iter: int = ICP_MAX_ITER,
             tol: float = ICP_TOL) -> list[IcpResult]:
    """Rigid ICP of each template onto the fixed ``path`` (n, 2) from every start angle, all in one batch; each template's best start."""
    p = np.asarray(path, dtype=np.float64)
    qs = [np.asarray(q, dtype=np.float64) for q in templates]
    for q in qs:
        _check(p, q)
    m = max(len(q) for q in qs)
    # templates padded to one length by repeating their last point: a duplicate never changes a nearest pairing
    q = np.stack([np.concatenate([q, np.repeat(q[-1:], m - len(q), axis=0)]) for q in qs])
    a = len(angles_deg)
    q = np.repeat(q, a, axis=0)  # (templates * angles, m, 2)
    r = np.tile(rotation(np.radians(np.asarray(angles_deg, dtype=np.float64))), (len(qs), 1, 1))
    t = p.mean(axis=0) - np.einsum("bij,bj->bi", r, q.mean(axis=1))
    hist = []
    prev = np.full(len(r), np.inf)
    rows = np.arange(len(r))[:, None]
    for _ in range(max_iter):
        j, d2 = _nearest(p, q @ r.transpose(0, 2, 1) + t[:, None])
        rms = np.sqrt(d2.mean(axis=1))
        hist.append(rms)
        if np.all(np.abs(prev - rms) < tol):
            break
        prev = rms
        r, t = _kabsch(q[rows, j], p)
    _, d2 = _nearest(p, q @ r.transpose(0, 2, 1) + t[:, None])
    final = np.sqrt(d2.mean(axis=1))
    hist.append(final)
    history = np.array(hist)
    out = []
    for k in range(len(qs)):
        best = k * a + int(np.argmin(final[k * a : (k + 1) * a]))
        out.append(IcpResult(r[best], t[best], float(final[best]), history[:, best]))
    return out


def icp(path: np.ndarray, template: np.ndarray, **options) -> IcpResult:
    """Rigid ICP of one ``template`` (m, 2) onto the fixed ``path`` (n, 2); the best start."""
    return icp_many(path, [template], **options)[0]


@dataclass(frozen=True)
class ShapeMatch:
    """pi_obj's output: per template its error L, ICP result, registered outline, and P(R | l)."""

    names: tuple[str, ...]
    errors: np.ndarray  # L per template, in [0, 1]
    fits: tuple[IcpResult, ...]
    registered: tuple[np.ndarray, ...]  # template'_j = Upsilon_j template_j
    posterior: np.ndarray  # P(R = j | l^1..l^Theta)


def shape_posterior(errors: np.ndarray, *, beta_ab: tuple[float, float] = L_BETA) -> np.ndarray:
    """P(R = j | l) ∝ Beta(l^j; a, b), uniform prior."""
    return np.exp(log_normalise(beta_logpdf(np.asarray(errors, dtype=np.float64), *beta_ab)))


def match_templates(path: np.ndarray, templates: Mapping[str, np.ndarray], *, rho_cm: float = ICP_RHO_CM, beta_ab: tuple[float, float] = L_BETA) -> ShapeMatch:
    """Match the path (cell centres, cm) to every template."""
    if rho_cm <= 0:
        raise ModelError(f"the ICP normalisation rho must be positive, not {rho_cm}")
    names = tuple(templates)
    fits = tuple(icp_many(path, [templates[n] for n in names]))
    errors = np.array([min(1.0, f.rms / rho_cm) for f in fits])
    registered = tuple(f.apply(np.asarray(templates[n], dtype=np.float64)) for n, f in zip(names, fits))
    return ShapeMatch(names, errors, fits, registered, shape_posterior(errors, beta_ab=beta_ab))
