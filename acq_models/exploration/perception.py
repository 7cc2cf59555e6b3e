"""pi_per: the material of a cell from texture E and compliance C (eqs 7.1-7.4, 2.6, 7.19).

P(E | m) = N(E; mu_E(m), sd_E(m)), P(C | m) = N(C; mu_C(m), sd_C(m)), E and C
independent given m, a uniform prior; repeated probes of a cell multiply their
likelihoods (the haptic grid's recursive update). No noise term is added to the
likelihood: the sensor noise of the perception test is unknown to the model.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

from acq_common.errors import ModelError
from acq_synthetic.exploration_world import MATERIALS, Sensor, feature_table

_LOG_2PI = np.log(2.0 * np.pi)


@dataclass(frozen=True)
class FeatureModel:
    """Per-material Gaussians of E and C; ``table`` (M, 4) rows of (mu_E, sd_E, mu_C, sd_C)."""

    materials: tuple[str, ...]
    table: np.ndarray

    def __post_init__(self) -> None:
        if self.table.shape != (len(self.materials), 4):
            raise ModelError(f"feature table must be ({len(self.materials)}, 4), not {self.table.shape}")
        if np.any(self.table[:, [1, 3]] <= 0):
            raise ModelError("feature standard deviations must be positive")

    @classmethod
    def standard(cls, materials: Sequence[str] = MATERIALS) -> "FeatureModel":
        """The world's stand-in features for ``materials``."""
        return cls(tuple(materials), feature_table(materials))

    def log_likelihood(self, e: np.ndarray | float, c: np.ndarray | float) -> np.ndarray:
        """log P(e | m) + log P(c | m) for each measurement -> (n, M)."""
        e = np.atleast_1d(np.asarray(e, dtype=np.float64))[:, None]
        c = np.atleast_1d(np.asarray(c, dtype=np.float64))[:, None]
        mu_e, sd_e, mu_c, sd_c = self.table.T
        le = -0.5 * ((e - mu_e) / sd_e) ** 2 - np.log(sd_e) - 0.5 * _LOG_2PI
        lc = -0.5 * ((c - mu_c) / sd_c) ** 2 - np.log(sd_c) - 0.5 * _LOG_2PI
        return le + lc

    def classify(self, e: np.ndarray, c: np.ndarray) -> int:
        """MAP material index of the fused measurements of one cell (eq 7.19): sum of log-likelihoods, argmax."""
        return int(np.argmax(self.log_likelihood(e, c).sum(axis=0)))


def perception_confusion(model: FeatureModel, sensor: Sensor, *, runs: int = 400, samples: int = 1, rng: np.random.Generator) -> np.ndarray:
    """The perception test: per material, ``runs`` trials fusing ``samples`` noisy probes; counts (M, M), rows true."""
    if runs < 1 or samples < 1:
        raise ModelError(f"the perception test needs runs >= 1 and samples >= 1 (got {runs}, {samples})")
    m = len(model.materials)
    out = np.zeros((m, m), np.int64)
    for true in range(m):
        z = sensor.sample(true, rng, runs * samples)
        ll = model.log_likelihood(z[:, 0], z[:, 1]).reshape(runs, samples, m).sum(axis=1)
        out[true] = np.bincount(np.argmax(ll, axis=1), minlength=m)
    return out
