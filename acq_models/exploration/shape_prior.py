"""The shape prior over cells (eqs 7.17-7.18): Gaussians on the registered templates.

GMM_j(v) = (1/n_j) Σ_i N(v; mu_i, sigma² I), mu_i the points of template'_j
(w_i and Σ are not printed: equal weights and sigma = 1.5 cm are stand-ins).
The shape term weights each template's GMM by P(R = j | l) and mixes it with a
uniform floor so that cells away from every template keep a chance:
F = lam F_raw / max F_raw + (1 - lam), F_raw(v) = Σ_j P(R = j | l) GMM_j(v).
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np

from acq_common.errors import ModelError

GMM_SIGMA_CM = 1.5
SHAPE_LAMBDA = 0.5


def gmm_density(cells: np.ndarray, centres: np.ndarray, *, sigma_cm: float = GMM_SIGMA_CM) -> np.ndarray:
    """Equal-weight isotropic GMM of ``centres`` (n, 2) at ``cells`` (N, 2) -> (N,)."""
    d2 = (cells * cells).sum(-1)[:, None] + (centres * centres).sum(-1)[None, :] - 2.0 * cells @ centres.T
    return np.exp(-0.5 * np.maximum(d2, 0.0) / sigma_cm**2).mean(axis=1) / (2.0 * np.pi * sigma_cm**2)


def shape_factor(cells: np.ndarray, registered: Sequence[np.ndarray], weights: np.ndarray, *,
                 sigma_cm: float = GMM_SIGMA_CM, lam: float = SHAPE_LAMBDA) -> np.ndarray:
    """F (N,) in [1 - lam, 1] at the cell centres ``cells`` (N, 2)."""
    if not 0 <= lam <= 1 or sigma_cm <= 0:
        raise ModelError(f"the shape term needs 0 <= lambda <= 1 and sigma > 0 (got {lam}, {sigma_cm})")
    raw = sum(w * gmm_density(cells, c, sigma_cm=sigma_cm) for w, c in zip(weights, registered))
    top = float(np.max(raw))
    return lam * raw / top + (1.0 - lam) if top > 0 else np.ones(len(cells))
