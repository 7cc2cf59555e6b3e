"""Inhibition of return (eq 7.11, with the exponent the text describes).

I(d) = 1 - f(d) / f(d*), f(d) = d^(alpha-1) (1-d)^(beta-1), d = distance / d_max,
d* = (alpha-1) / (alpha+beta-2) the mode of f; I(0) = 1. The printed exponent
(1-d)^(1-beta) grows with d and cannot be normalised: the current cell is fully
inhibited, its neighbours barely, distant cells strongly, as the thesis says.
"""

from __future__ import annotations

import numpy as np

from acq_common.errors import ModelError

IOR_ALPHA = 1.01
IOR_BETA = 9.0


def inhibition(distance: np.ndarray, d_max: float, *, alpha: float = IOR_ALPHA, beta: float = IOR_BETA) -> np.ndarray:
    """I in [0, 1] (1 = fully inhibited) of candidates ``distance`` (cm) from the current cell."""
    if not (alpha > 1 and beta > 1 and d_max > 0):
        raise ModelError(f"inhibition needs alpha > 1, beta > 1 and d_max > 0 (got {alpha}, {beta}, {d_max})")
    d = np.clip(np.asarray(distance, dtype=np.float64) / d_max, 0.0, 1.0)
    mode = (alpha - 1.0) / (alpha + beta - 2.0)

    def log_f(x):
        return (alpha - 1.0) * np.log(x) + (beta - 1.0) * np.log1p(-x)

    with np.errstate(divide="ignore"):
        ratio = np.exp(log_f(np.where(d > 0, d, 1.0)) - log_f(mode))
    return np.where(d > 0, np.clip(1.0 - ratio, 0.0, 1.0), 1.0)
