"""The thesis's experiments: many paired exploration runs, and the perception test.

Runs are paired across configurations: run r starts from the r-th start cell
(``default_rng(seed).integers(0, cells, runs)``) and draws its sensor noise
from ``default_rng([seed, r, a])``, a the 1-based number of the task's
material, so a fixed seed gives the same runs.
"""

from __future__ import annotations

from collections.abc import Callable, Container
from dataclasses import dataclass

import numpy as np

from acq_common.errors import ModelError
from acq_synthetic.exploration_world import Layout, Sensor, feature_table

from ..stats import confusion
from .loop import ExplorationRun, explore
from .perception import FeatureModel, perception_confusion
from .target import TargetConfig


def sem(x: np.ndarray, axis: int = 0) -> np.ndarray:
    """Standard error of the mean along ``axis`` (0 for a single run)."""
    x = np.asarray(x, dtype=np.float64)
    n = x.shape[axis]
    return np.std(x, axis=axis, ddof=1) / np.sqrt(n) if n > 1 else np.zeros(np.delete(x.shape, axis))


@dataclass
class Simulation:
    """Paired runs of one task and configuration."""

    task: str
    material: str
    config: TargetConfig
    seed: int
    noise_frac: float
    runs: list[ExplorationRun]
    materials: tuple[str, ...]
    border_cells: int

    @property
    def gamma(self) -> np.ndarray:
        """(runs, iterations + 1)."""
        return np.stack([r.gamma for r in self.runs])

    def confusion(self) -> np.ndarray:
        """Every probe: the probed cell's true material (rows) against its MAP after the probe (columns)."""
        true = [self.materials[i] for r in self.runs for i in r.true_material]
        seen = [self.materials[i] for r in self.runs for i in r.perceived]
        return confusion(true, seen, self.materials)

    def summary(self) -> dict:
        """The JSON summary ``handle explore simulate --json`` prints."""
        g = self.gamma
        share = np.array([r.border_share for r in self.runs])
        distinct = np.array([r.distinct_cells for r in self.runs])
        conf = self.confusion()
        return {
            "task": self.task, "material": self.material, "without": list(self.config.off), "runs": len(self.runs),
            "iterations": g.shape[1] - 1, "seed": self.seed, "noise_frac": self.noise_frac, "ties": self.config.ties,
            "saliency": self.config.saliency_mode, "border_cells": self.border_cells, "gamma_units": "cm",
            "gamma_mean": g.mean(axis=0).tolist(), "gamma_sem": sem(g).tolist(),
            "border_share": float(share.mean()), "border_share_sem": float(sem(share)),
            "distinct_cells": float(distinct.mean()), "distinct_cells_sem": float(sem(distinct)),
            "materials": list(self.materials), "rows": "true", "confusion": conf.tolist(),
            "accuracy": float(np.trace(conf) / max(conf.sum(), 1)),
        }


def simulate(layout: Layout, task: str, config: TargetConfig, *, runs: int = 100, iterations: int = 100, seed: int = 2017,
             noise_frac: float = 0.5, keep: Container[int] = (), keep_runs: Container[int] = (),
             progress: Callable[[int], None] | None = None) -> Simulation:
    """``runs`` paired runs of ``task`` under ``config``; decisions at iterations ``keep`` are kept for runs ``keep_runs``."""
    if runs < 1:
        raise ModelError(f"need at least one run, not {runs}")
    target = layout.task_material(task)
    model = FeatureModel.standard(layout.materials)
    sensor = Sensor(feature_table(layout.materials), noise_frac)
    starts = layout.start_cells(runs, seed)
    out = []
    for r, start in enumerate(starts):
        rng = np.random.default_rng([seed, r, target + 1])
        out.append(explore(layout, model, target, config, int(start), rng, sensor, iterations=iterations,
                           keep=keep if r in keep_runs else ()))
        if progress:
            progress(r + 1)
    n_border = int(layout.border_cells(target).sum())
    return Simulation(task, layout.materials[target], config, seed, noise_frac, out, layout.materials, n_border)


def perception_test(materials, *, runs: int = 400, samples: int = 1, noise_frac: float = 0.5, seed: int = 2017) -> np.ndarray:
    """The §7.7.2 perception test with the world's stand-in features: counts (M, M), rows true."""
    model = FeatureModel.standard(materials)
    sensor = Sensor(feature_table(materials), noise_frac)
    return perception_confusion(model, sensor, runs=runs, samples=samples, rng=np.random.default_rng(seed))
