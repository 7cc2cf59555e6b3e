"""Haptic saliency (eqs 7.13-7.15): a Sobel edge of the target-material map.

Omega_v = P(M_v = a) (eq 7.15 with b = "any other material"). S_v =
max(|s_x|, |s_y|) / 4 with the 3 x 3 Sobel kernels over v's 8 neighbours
(4 is the largest response for values in [0, 1]). Grid edges repeat their
values. ``masked`` (the default): an unexplored cell in v's window takes the
mean Omega of the explored cells of that window, and a window with no
explored cell gives S = 0; ``literal`` uses every cell's Omega as it is
(an unexplored cell then has Omega = 1/M, which makes the edge of any
explored target patch look salient).
"""

from __future__ import annotations

import numpy as np

from acq_common.errors import ModelError

SOBEL_X = np.array([[-1.0, 0.0, 1.0], [-2.0, 0.0, 2.0], [-1.0, 0.0, 1.0]])  # rows dy = -1..1, columns dx = -1..1
SOBEL_Y = SOBEL_X.T
S_NORM = 4.0
MODES = ("masked", "literal")


def _windows(a: np.ndarray) -> np.ndarray:
    """(3, 3, ny, nx): a's value at offset (dy, dx) of every cell, edges repeated."""
    ny, nx = a.shape
    p = np.pad(a, 1, mode="edge")
    return np.stack([np.stack([p[1 + dy : 1 + dy + ny, 1 + dx : 1 + dx + nx] for dx in (-1, 0, 1)]) for dy in (-1, 0, 1)])


def saliency(omega: np.ndarray, explored: np.ndarray, *, mode: str = "masked") -> np.ndarray:
    """S in [0, 1] per cell from the map ``omega`` (ny, nx) and the explored mask."""
    if mode not in MODES:
        raise ModelError(f"saliency mode must be one of {', '.join(MODES)}, not {mode!r}")
    if np.shape(omega) != np.shape(explored) or np.ndim(omega) != 2:
        raise ModelError(f"saliency needs a 2-D map and an explored mask of one shape, not {np.shape(omega)} and {np.shape(explored)}")
    w = _windows(np.asarray(omega, dtype=np.float64))
    if mode == "masked":
        m = _windows(np.asarray(explored, dtype=np.float64))
        count = m.sum(axis=(0, 1))
        fill = np.divide((w * m).sum(axis=(0, 1)), count, out=np.zeros_like(count), where=count > 0)
        w = m * w + (1.0 - m) * fill
    sx = np.einsum("ij,ij...->...", SOBEL_X, w)
    sy = np.einsum("ij,ij...->...", SOBEL_Y, w)
    s = np.maximum(np.abs(sx), np.abs(sy)) / S_NORM
    if mode == "masked":
        s = np.where(count > 0, s, 0.0)
    return np.clip(s, 0.0, 1.0)
