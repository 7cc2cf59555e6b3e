"""The thesis's ablation findings, reproduced qualitatively on paired runs.

Absolute Gamma cannot be compared with the thesis (its layout, units and values
are not printed): only the orderings it reports, on 8 paired runs of 100
iterations from the shared start cells (seed 2017). The tolerances are the
spec's: C1 -U leaves Gamma(100) above the full model on every task, with fewer
than 30 distinct cells of 101; C2 the full model's border share is at least
twice that of -S on T1 and T2; C4 the full model's border-share gain over -S is
smallest on T3. C3 (Gamma_full(100) < Gamma_-S(100)), weak and
layout-sensitive, and the -R and -I findings are reported by
bench/bench_exploration.py, not asserted.
"""

from __future__ import annotations

import numpy as np
import pytest

from acq_models.exploration.experiments import simulate
from acq_models.exploration.target import TargetConfig
from acq_synthetic.exploration_world import load_layout

RUNS = 8
TASKS = ("T1", "T2", "T3")


@pytest.fixture(scope="module")
def sims():
    layout = load_layout()
    return {(task, off): simulate(layout, task, TargetConfig.without(off), runs=RUNS, iterations=100, seed=2017)
            for task in TASKS for off in ((), ("U",), ("S",))}


def _share(sim) -> float:
    return float(np.mean([r.border_share for r in sim.runs]))


@pytest.mark.parametrize("task", TASKS)
def test_c1_without_uncertainty_the_loop_returns_to_resolved_cells(sims, task):
    full, no_u = sims[task, ()], sims[task, ("U",)]
    assert no_u.gamma[:, -1].mean() > full.gamma[:, -1].mean()
    assert np.mean([r.distinct_cells for r in no_u.runs]) < 30


@pytest.mark.parametrize("task", ("T1", "T2"))
def test_c2_without_saliency_the_border_is_no_longer_followed(sims, task):
    assert _share(sims[task, ()]) >= 2 * _share(sims[task, ("S",)])


def test_c4_saliency_helps_least_on_the_wood_task(sims):
    gain = {t: _share(sims[t, ()]) - _share(sims[t, ("S",)]) for t in TASKS}
    assert gain["T3"] < min(gain["T1"], gain["T2"])
