"""Model throughput: grasp windowing and inference, softness posterior and haptic-map updates.

Run: ``python -m bench.bench_models [--seconds S]``. Prints numbers; asserts nothing.
"""

from __future__ import annotations

import argparse
import time

import numpy as np


def _rate(fn, count: int, seconds: float) -> float:
    """Calls of ``fn`` (each handling ``count`` items) for about ``seconds``; items per second."""
    fn()  # warm up
    n, t0 = 0, time.perf_counter()
    while True:
        fn()
        n += 1
        dt = time.perf_counter() - t0
        if dt >= seconds:
            return n * count / dt


def bench_grasp(seconds: float) -> None:
    from acq_models.grasp import GraspModel, windows_from_stream
    from acq_synthetic.scenarios import GraspScenario
    from formats.regions import PRIMITIVES, RegionTable

    regions = RegionTable.load()
    rng = np.random.default_rng(0)
    train = rng.integers(0, 3, size=(700, 15))
    model = GraspModel.train(train, [PRIMITIVES[i % 7] for i in range(700)])
    levels = rng.integers(0, 3, size=(100_000, 15))
    print(f"grasp inference (posterior + MAP, 15 regions, 7 primitives): {_rate(lambda: model.predict(levels), len(levels), seconds):,.0f} windows/s")
    scenario = GraspScenario([(p, 2.0) for p in PRIMITIVES] * 4, seed=1)
    t = np.arange(0, scenario.duration_s, 1 / 500)
    frames = scenario.block("tekscan/pressure", t)
    t_ns = (t * 1e9).astype(np.int64)
    rate = _rate(lambda: windows_from_stream(t_ns, frames, regions=regions), len(frames), seconds)
    print(f"grasp windowing (500 ms windows, region means, 361 elements): {rate:,.0f} frames/s = {rate / 500:,.0f}x real time at 500 Hz")


def bench_grasp_file(seconds: float) -> None:
    """Recording file -> windows -> posterior, as ``handle grasp infer RECORDING`` does."""
    import os
    import tempfile

    from acq_models.grasp import GraspModel
    from acq_models.inputs import windows_of
    from acq_synthetic.scenarios import GraspScenario, record_grasp
    from formats.regions import PRIMITIVES

    rng = np.random.default_rng(1)
    model = GraspModel.train(rng.integers(0, 3, size=(700, 15)), [PRIMITIVES[i % 7] for i in range(700)])
    scenario = GraspScenario([(p, 2.0) for p in PRIMITIVES] * 4, seed=2)  # 56 s at 500 Hz
    with tempfile.TemporaryDirectory() as tmp:
        for suffix in ("mcap", "xml"):
            path = os.path.join(tmp, f"grasp.{suffix}")
            record_grasp(path, scenario)
            frames = int(scenario.duration_s * 500)
            rate = _rate(lambda: model.infer(windows_of(path)), frames, seconds)
            print(f"grasp from a {suffix.upper()} file (load + windows + posterior): {rate:,.0f} frames/s = {rate / 500:,.0f}x real time at 500 Hz")


def bench_softness(seconds: float) -> None:
    from acq_models.haptic_grid import HapticGrid
    from acq_models.softness import PressFit, SoftnessModel

    rng = np.random.default_rng(0)
    presses = []
    for m, (n1, a1) in {"soft": (1000, 170), "medium": (3300, 270), "hard": (9500, 950)}.items():
        for _ in range(10):
            presses.append(PressFit(m, n1 * rng.normal(1, 0.05), rng.normal(20, 5), a1 * rng.normal(1, 0.1), rng.normal(-80, 20), 0, 0, 20, 0, 0, 0, 0, 0.3, 800))
    model = SoftnessModel.train(presses)
    n = 10_000
    x, y = rng.uniform(0, 50, n), rng.uniform(0, 50, n)
    N = np.column_stack([rng.normal(3300, 300, n), rng.normal(20, 5, n)])
    A = np.column_stack([rng.normal(270, 30, n), rng.normal(-80, 20, n)])
    print(f"softness likelihood (two 2-D Gaussians per material, 3 materials): {_rate(lambda: model.log_likelihood(N, A), n, seconds):,.0f} presses/s")
    ll = model.log_likelihood(N, A)

    def batch():
        grid = HapticGrid.create(model.materials, (0, 50), (0, 50), 1.0)
        grid.update(x, y, ll)

    print(f"haptic map update, batch of {n} presses on 51 x 51 cells: {_rate(batch, n, seconds):,.0f} presses/s")
    grid = HapticGrid.create(model.materials, (0, 50), (0, 50), 1.0)
    k = 2000

    def one_by_one():
        for i in range(k):
            grid.update(x[i : i + 1], y[i : i + 1], ll[i : i + 1])

    print(f"haptic map update, one press at a time (live use): {_rate(one_by_one, k, seconds):,.0f} presses/s")
    grid = HapticGrid.create(model.materials, (0, 50), (0, 50), 1.0)
    grid.update(x[:500], y[:500], ll[:500])
    print(f"haptic map extrapolation, 51 x 51 cells: {_rate(grid.extrapolated, 1, seconds):,.0f} grids/s")


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--seconds", type=float, default=1.0, help="time per measurement (default 1 s)")
    args = parser.parse_args()
    bench_grasp(args.seconds)
    bench_grasp_file(args.seconds)
    bench_softness(args.seconds)


if __name__ == "__main__":
    main()
