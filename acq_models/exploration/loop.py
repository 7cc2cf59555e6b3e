"""One exploration run (thesis §7.7.3) and its performance measure Gamma (eq 7.20).

A run probes 1 + ``iterations`` cells: the start cell, then every next target.
After probe k the probed cell's posterior is updated (the haptic grid's
recursive update), Gamma_k is recorded over the cells visited so far, and
pi_obj and pi_tar choose probe k + 1.
Gamma = Σ_i min_{v in V} ||b_i - v||, in cm, over the ground-truth cells
B (cells of the target material with a 4-neighbour of another material) and
the visited cells V; it never rises.
"""

from __future__ import annotations

from collections.abc import Container
from dataclasses import dataclass, field

import numpy as np

from acq_common.errors import ModelError
from acq_synthetic.exploration_world import Layout, Sensor

from ..haptic_grid import HapticGrid
from .perception import FeatureModel
from .target import TargetConfig, TargetResult, decide

BORDER_BAND_CM = 1.5  # a probe within this distance of B counts as on the border


def grid_for(layout: Layout) -> HapticGrid:
    """A uniform haptic grid with the layout's cells (cell (iy, ix) centred at ((ix + .5) c, (iy + .5) c))."""
    ny, nx = layout.shape
    c = layout.cell_cm
    grid = HapticGrid.create(layout.materials, (0.0, (nx - 0.5) * c), (0.0, (ny - 0.5) * c), c)
    if grid.shape != layout.shape:
        raise ModelError(f"grid {grid.shape} does not match the layout {layout.shape}")
    return grid


class GammaTracker:
    """Gamma and the distance to B of every probe, updated one visited cell at a time."""

    def __init__(self, centres: np.ndarray, border: np.ndarray) -> None:
        b = centres[np.flatnonzero(border.ravel())]
        if len(b) == 0:
            raise ModelError("the task's material has no border cell in this layout")
        self._dist = np.hypot(centres[:, None, 0] - b[None, :, 0], centres[:, None, 1] - b[None, :, 1])  # (cells, |B|)
        self._nearest = np.full(len(b), np.inf)

    def visit(self, cell: int) -> float:
        """Add a visited cell; the new Gamma."""
        np.minimum(self._nearest, self._dist[cell], out=self._nearest)
        return float(self._nearest.sum())

    def to_border(self, cell: int) -> float:
        """Distance (cm) from ``cell`` to the nearest border cell."""
        return float(self._dist[cell].min())


@dataclass
class ExplorationRun:
    """``path`` flat cell indices (1 + iterations), ``gamma`` per probe, the final grid, decisions kept for plots."""

    path: np.ndarray
    gamma: np.ndarray
    grid: HapticGrid
    border_share: float
    distinct_cells: int
    true_material: np.ndarray  # per probe
    perceived: np.ndarray  # MAP of the probed cell after the probe
    kept: dict[int, TargetResult] = field(default_factory=dict)


def explore(layout: Layout, model: FeatureModel, target: int, cfg: TargetConfig, start: int, rng: np.random.Generator,
            sensor: Sensor, *, iterations: int = 100, keep: Container[int] = ()) -> ExplorationRun:
    """Run the loop from flat cell ``start`` for task material index ``target``; ``keep`` names iterations whose decision is kept."""
    if iterations < 0 or not 0 <= start < layout.n_cells:
        raise ModelError(f"need iterations >= 0 and a start cell in 0..{layout.n_cells - 1} (got {iterations}, {start})")
    grid = grid_for(layout)
    centres = layout.centres()
    truth = layout.truth.ravel()
    nx = layout.shape[1]
    gamma = GammaTracker(centres, layout.border_cells(target))
    path, gam, true, seen, near = [], [], [], [], 0
    kept: dict[int, TargetResult] = {}
    cell = int(start)
    for k in range(iterations + 1):
        z = sensor.sample(int(truth[cell]), rng)
        x, y = centres[cell]
        grid.update(x, y, model.log_likelihood(z[:, 0], z[:, 1]))
        path.append(cell)
        true.append(int(truth[cell]))
        seen.append(int(np.argmax(grid.log_post[cell // nx, cell % nx])))
        gam.append(gamma.visit(cell))
        near += gamma.to_border(cell) <= BORDER_BAND_CM + 1e-9
        if k == iterations:
            break
        decision = decide(grid.posterior, grid.explored, cell, centres[path], centres, layout.templates, target, layout.diagonal_cm, cfg, rng)
        if k in keep:
            kept[k] = decision
        cell = decision.next_cell
    p = np.array(path)
    return ExplorationRun(p, np.array(gam), grid, near / len(p), len(np.unique(p)), np.array(true), np.array(seen), kept)
