"""Active exploration: runs per second of each configuration, and the Gamma tables of the ablations.

Run: ``python -m bench.bench_exploration [--runs N] [--iterations K] [--seed S] [--tasks T1 T2 T3]``.
Prints, per task, Gamma at a few iterations (paired mean ± SEM over the runs),
the border share and distinct cells of the full model and each single-term
ablation, the paired Gamma(end) difference to the full model, and the time per
run; then the perception test at three noise levels (Fig 7.15). Asserts nothing.
"""

from __future__ import annotations

import argparse
import time

import numpy as np


def _label(off) -> str:
    return "full" if not off else "-" + "".join(off)


def bench_task(layout, task: str, runs: int, iterations: int, seed: int) -> None:
    from acq_models.exploration.experiments import sem, simulate
    from acq_models.exploration.target import TERMS, TargetConfig

    print(f"\n{task}: borders of {layout.tasks[task]} ({int(layout.border_cells(layout.task_material(task)).sum())} cells), "
          f"{runs} paired runs x {iterations} iterations, seed {seed}")
    marks = sorted({0, iterations // 4, iterations // 2, iterations})
    print("config  " + "".join(f"   Gamma({k:d})      " for k in marks) + " border share  distinct   d Gamma(end) vs full   runs/s")
    full = None
    for off in ((), *((t,) for t in TERMS)):
        t0 = time.perf_counter()
        sim = simulate(layout, task, TargetConfig.without(off), runs=runs, iterations=iterations, seed=seed)
        rate = runs / (time.perf_counter() - t0)
        g = sim.gamma
        if full is None:
            full = g
        diff = g[:, -1] - full[:, -1]
        cells = "".join(f"{g[:, k].mean():8.1f} ± {sem(g[:, k]):5.1f}  " for k in marks)
        share = np.array([r.border_share for r in sim.runs])
        distinct = np.array([r.distinct_cells for r in sim.runs])
        print(f"{_label(off):6s}  {cells}  {share.mean():.3f} ± {sem(share):.3f}  {distinct.mean():6.1f}   "
              f"{diff.mean():+8.1f} ± {sem(diff):5.1f}        {rate:6.2f}")


def bench_perception(seed: int) -> None:
    from acq_models.exploration.experiments import perception_test
    from acq_synthetic.exploration_world import MATERIALS

    print("\nperception test, 400 trials per material (Fig 7.15: accuracy against noise)")
    print("noise_frac   1 sample   5 samples   trials/s")
    for frac in (0.25, 0.5, 1.0):
        accs = []
        t0 = time.perf_counter()
        for samples in (1, 5):
            c = perception_test(MATERIALS, runs=400, samples=samples, noise_frac=frac, seed=seed)
            accs.append(np.trace(c) / c.sum())
        rate = 2 * 400 * len(MATERIALS) / (time.perf_counter() - t0)
        print(f"{frac:10.2f}   {accs[0]:8.3f}   {accs[1]:9.3f}   {rate:9,.0f}")


def main() -> None:
    from acq_synthetic.exploration_world import load_layout

    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--runs", type=int, default=20, help="paired runs per configuration (default 20; the thesis: 100)")
    p.add_argument("--iterations", type=int, default=100)
    p.add_argument("--seed", type=int, default=2017)
    p.add_argument("--tasks", nargs="+", default=["T1", "T2", "T3"])
    p.add_argument("--layout", help="layout file (default: the shipped stand-in)")
    args = p.parse_args()
    layout = load_layout(args.layout)
    for task in args.tasks:
        bench_task(layout, task, args.runs, args.iterations, args.seed)
    bench_perception(args.seed)


if __name__ == "__main__":
    main()
