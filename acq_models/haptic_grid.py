"""The probabilistic haptic map: a grid of per-cell material distributions.

Cells are ``cell_cm`` squares over (x, y) of the tracker frame. Every cell
starts uniform over the materials. A press at (x, y) with likelihood
P(z | M) updates its cell recursively,
P(M_v | z_1..n) ∝ P(z_n | M_v) P(M_v | z_1..n-1), cells independent; the
update runs in log space, and a batch of presses is the same as applying them
one by one (the product commutes). Cell entropy H = −Σ P log2 P.

Extrapolation (post-processing): every unexplored cell takes the mean of its
8 neighbours' distributions weighted by 1 / max(H, ``h_floor``), all
neighbours read from the grid before extrapolation (one pass).
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

from acq_common.errors import ModelError

from .stats import entropy_bits, log_normalise

H_FLOOR = 1e-3  # bits; guards the 1/H weight of fully certain cells
_NEIGHBOURS = [(dy, dx) for dy in (-1, 0, 1) for dx in (-1, 0, 1) if (dy, dx) != (0, 0)]


@dataclass
class HapticGrid:
    """``log_post`` (ny, nx, M) log posteriors; ``presses`` (ny, nx) presses per cell."""

    materials: tuple[str, ...]
    x0: float
    y0: float
    cell_cm: float
    log_post: np.ndarray
    presses: np.ndarray

    @classmethod
    def create(cls, materials: Sequence[str], x_range: tuple[float, float], y_range: tuple[float, float], cell_cm: float = 1.0) -> "HapticGrid":
        """A uniform grid whose cells cover ``x_range`` x ``y_range`` (cm), aligned to multiples of ``cell_cm``."""
        if cell_cm <= 0:
            raise ModelError(f"cell size must be positive, not {cell_cm}")
        if len(materials) < 2:
            raise ModelError("a haptic map needs at least 2 materials")
        x0 = np.floor(x_range[0] / cell_cm) * cell_cm
        y0 = np.floor(y_range[0] / cell_cm) * cell_cm
        nx = max(1, int(np.floor((x_range[1] - x0) / cell_cm)) + 1)
        ny = max(1, int(np.floor((y_range[1] - y0) / cell_cm)) + 1)
        m = len(materials)
        return cls(tuple(materials), float(x0), float(y0), float(cell_cm), np.full((ny, nx, m), -np.log(m)), np.zeros((ny, nx), np.int64))

    @classmethod
    def around(cls, materials: Sequence[str], x: np.ndarray, y: np.ndarray, cell_cm: float = 1.0, margin_cells: int = 1) -> "HapticGrid":
        """A grid covering the points (x, y) plus ``margin_cells`` cells on every side."""
        if len(x) == 0:
            raise ModelError("no press positions to place a grid around")
        pad = margin_cells * cell_cm
        return cls.create(materials, (float(np.min(x)) - pad, float(np.max(x)) + pad), (float(np.min(y)) - pad, float(np.max(y)) + pad), cell_cm)

    @property
    def shape(self) -> tuple[int, int]:
        return self.presses.shape

    def cell_of(self, x: np.ndarray, y: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(iy, ix) of each point; ModelError if a point lies outside the grid."""
        ix = np.floor((np.asarray(x, dtype=np.float64) - self.x0) / self.cell_cm).astype(np.int64)
        iy = np.floor((np.asarray(y, dtype=np.float64) - self.y0) / self.cell_cm).astype(np.int64)
        ny, nx = self.shape
        bad = (ix < 0) | (ix >= nx) | (iy < 0) | (iy >= ny)
        if np.any(bad):
            raise ModelError(f"{int(bad.sum())} press position(s) outside the grid x {self.x0}..{self.x0 + nx * self.cell_cm}, y {self.y0}..{self.y0 + ny * self.cell_cm} cm")
        return iy, ix

    def cell_centres(self) -> tuple[np.ndarray, np.ndarray]:
        """x (nx,) and y (ny,) of the cell centres."""
        ny, nx = self.shape
        return self.x0 + (np.arange(nx) + 0.5) * self.cell_cm, self.y0 + (np.arange(ny) + 0.5) * self.cell_cm

    def update(self, x: np.ndarray | float, y: np.ndarray | float, log_lik: np.ndarray) -> None:
        """Apply presses at (x, y) with log P(z | M) rows ``log_lik`` (n, M)."""
        ll = np.atleast_2d(np.asarray(log_lik, dtype=np.float64))
        if ll.shape[1] != len(self.materials):
            raise ModelError(f"likelihoods have {ll.shape[1]} materials, the grid {len(self.materials)}")
        if not np.all(np.isfinite(ll)):
            raise ModelError("a press likelihood is not finite (log P = -inf or NaN)")
        iy, ix = self.cell_of(np.atleast_1d(x), np.atleast_1d(y))
        np.add.at(self.log_post, (iy, ix), ll)
        np.add.at(self.presses, (iy, ix), 1)
        touched = np.unique(iy * self.shape[1] + ix)
        ty, tx = np.divmod(touched, self.shape[1])
        self.log_post[ty, tx] = log_normalise(self.log_post[ty, tx], axis=-1)

    @property
    def posterior(self) -> np.ndarray:
        return np.exp(self.log_post)

    @property
    def explored(self) -> np.ndarray:
        return self.presses > 0

    def entropy(self) -> np.ndarray:
        return entropy_bits(self.posterior)

    def map_index(self) -> np.ndarray:
        """MAP material index per cell (ny, nx); -1 where the cell is still uniform."""
        return map_index(self.posterior)

    def extrapolated(self, *, h_floor: float = H_FLOOR) -> np.ndarray:
        """Posterior (ny, nx, M) with every unexplored cell replaced by the entropy-weighted mean of its 8 neighbours."""
        return extrapolate(self.posterior, self.explored, h_floor=h_floor)


def map_index(posterior: np.ndarray, *, unknown: int = -1) -> np.ndarray:
    """argmax over materials per cell, ``unknown`` where all materials are equally likely."""
    p = np.asarray(posterior, dtype=np.float64)
    out = np.argmax(p, axis=-1)
    return np.where(np.ptp(p, axis=-1) <= 1e-12, unknown, out)


def extrapolate(posterior: np.ndarray, explored: np.ndarray, *, h_floor: float = H_FLOOR) -> np.ndarray:
    """One pass of entropy-weighted neighbour averaging over the unexplored cells."""
    if h_floor <= 0:
        raise ModelError("h_floor must be positive (it guards 1/H at H = 0)")
    p = np.asarray(posterior, dtype=np.float64)
    ny, nx, m = p.shape
    w = 1.0 / np.maximum(entropy_bits(p), h_floor)
    pp = np.zeros((ny + 2, nx + 2, m))
    pw = np.zeros((ny + 2, nx + 2))
    pp[1:-1, 1:-1] = p * w[..., None]
    pw[1:-1, 1:-1] = w
    acc = np.zeros_like(p)
    tot = np.zeros((ny, nx))
    for dy, dx in _NEIGHBOURS:
        acc += pp[1 + dy : 1 + dy + ny, 1 + dx : 1 + dx + nx]
        tot += pw[1 + dy : 1 + dy + ny, 1 + dx : 1 + dx + nx]
    out = p.copy()
    fill = ~np.asarray(explored, bool) & (tot > 0)
    out[fill] = acc[fill] / tot[fill][:, None]
    return out
