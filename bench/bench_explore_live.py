"""The live exploration loop in the simulated lab: press release -> next target, idle and loaded.

Run: ``python -m bench.bench_explore_live [--seconds 30] [--busy 0 2] [--seed 0]``.
For each load (``--busy N``: N processes spinning ``while True: pass``
alongside), one run of ``handle demo --scenario explore``'s lab: the Tekscan
and Liberty simulators steered by the targets, their clients publishing live
samples at 30 Hz, a real ``handle explore live``. Prints, judged on the
samples' own timestamps (one host clock): release sample -> target arriving
at a subscriber, and release sample -> the explorer publishing it; how many
recorded presses got a target and went where the target before them said;
and the host's load average. Asserts nothing.
"""

from __future__ import annotations

import argparse
import io
import os
import subprocess
import sys
import tempfile

import numpy as np


def _stats(values) -> str:
    v = np.asarray(values, dtype=np.float64)
    if not len(v):
        return "none"
    return (f"n {len(v):3d}  median {np.median(v):6.1f}  p90 {np.percentile(v, 90):6.1f}  max {v.max():7.1f} ms  "
            f"over 100 ms: {int((v >= 100).sum())}")


def bench_load(busy: int, seconds: float, seed: int) -> None:
    from replay.explore_lab import explore_in_lab

    load = [subprocess.Popen([sys.executable, "-c", "while True: pass"]) for _ in range(busy)]
    try:
        with tempfile.TemporaryDirectory() as tmp:
            before = os.getloadavg()[0]
            found = explore_in_lab(tmp, seconds=seconds, runs=1, seed=seed, out=io.StringIO())
            after = os.getloadavg()[0]
            with open(os.path.join(tmp, "logs", "explore-1.log"), encoding="utf-8") as f:
                notes = [line.strip() for line in f if line.startswith("skipped") or "presses explored" in line]
    finally:
        for p in load:
            p.kill()
        for p in load:
            p.wait()
    (r,) = found.reports.values()
    rec = r["recording"]
    print(f"\n{busy} busy process(es), load average {before:.1f} -> {after:.1f}; {seconds:g} s run")
    print(f"  release sample -> target at a subscriber: {_stats(r['latency_ms'])}")
    print(f"  release sample -> explorer publishes:     {_stats(r['to_publish_ms'])}")
    print(f"  recorded presses {rec['presses']}, with a target {rec['with_target']}, at the target before them "
          f"{rec['at_the_target']} of {rec['after_a_target']}; explorer presses {r['presses']}")
    for line in notes:
        print(f"  explorer: {line}")


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--seconds", type=float, default=30.0, help="length of each run (default 30)")
    p.add_argument("--busy", type=int, nargs="+", default=[0, os.cpu_count() or 2],
                   help="busy processes alongside, one run per value (default: 0 and one per core)")
    p.add_argument("--seed", type=int, default=0, help="seed of the touch world (default 0)")
    args = p.parse_args(argv)
    print(f"live exploration loop, {os.cpu_count()} cores")
    for busy in args.busy:
        bench_load(busy, args.seconds, args.seed)
    return 0


if __name__ == "__main__":
    sys.exit(main())
