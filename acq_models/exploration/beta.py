"""Beta densities in log space, with the argument clipped away from 0 and 1."""

from __future__ import annotations

import math

import numpy as np

BETA_EPS = 1e-3  # Beta arguments are clipped to [eps, 1 - eps]: a density of 0 would make a score -inf


def beta_logpdf(x: np.ndarray | float, a: float, b: float, *, eps: float = BETA_EPS) -> np.ndarray:
    """log Beta(x; a, b) with ``x`` clipped to [eps, 1 - eps]."""
    xc = np.clip(np.asarray(x, dtype=np.float64), eps, 1.0 - eps)
    log_norm = math.lgamma(a + b) - math.lgamma(a) - math.lgamma(b)
    return log_norm + (a - 1.0) * np.log(xc) + (b - 1.0) * np.log1p(-xc)
