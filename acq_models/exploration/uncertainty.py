"""Cell uncertainty (eqs 2.7, 7.12): U = H(M_v) / log2(M), 1 for an unexplored cell."""

from __future__ import annotations

import numpy as np

from ..stats import entropy_bits


def uncertainty(posterior: np.ndarray) -> np.ndarray:
    """Normalised entropy of each cell's material distribution (..., M) -> (...), in [0, 1]."""
    p = np.asarray(posterior, dtype=np.float64)
    return np.clip(entropy_bits(p) / np.log2(p.shape[-1]), 0.0, 1.0)
