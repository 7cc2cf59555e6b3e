"""Dataset conversion throughput: a multi-session study folder converted with 1 and 2
worker processes and on a Dask local cluster.

    python -m bench.bench_batch [--sessions 4] [--runs 2] [--seconds 20] [--to xml]

The study holds SESSIONS sessions of RUNS runs, each with a Tekscan, a CyberGlove and a
Polhemus recording (MCAP, synthetic signals); every configuration converts all of it to
``--to`` into a fresh folder. Prints recordings/s, input MB/s and samples/s, and the
speed-up over one worker. Asserts nothing.
"""

from __future__ import annotations

import argparse
import os
import tempfile
import time

from acq_synthetic.recordings import synthesize
from importers.batch import convert_many, find_recordings

DEVICES = (("grip", "tekscan"), ("glove", "cyberglove"), ("track", "polhemus"))


def make_study(root: str, sessions: int, runs: int, seconds: float) -> int:
    seed = 0
    for s in range(sessions):
        for r in range(1, runs + 1):
            run_dir = os.path.join(root, f"s{s + 1}", f"run-{r:03d}")
            os.makedirs(run_dir)
            for cid, device in DEVICES:
                seed += 1
                synthesize(device, os.path.join(run_dir, f"{cid}.mcap"), seconds=seconds, seed=seed,
                           client_id=cid, progress=False)
    return sum(os.path.getsize(os.path.join(d, f)) for d, _, fs in os.walk(root) for f in fs)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="python -m bench.bench_batch", description=__doc__,
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--sessions", type=int, default=4)
    ap.add_argument("--runs", type=int, default=2)
    ap.add_argument("--seconds", type=float, default=20.0, help="seconds of data per recording (default 20)")
    ap.add_argument("--to", default="xml", choices=("xml", "mcap", "csv", "parquet"))
    args = ap.parse_args(argv)
    with tempfile.TemporaryDirectory(prefix="bench-batch-") as tmp:
        study = os.path.join(tmp, "study")
        size = make_study(study, args.sessions, args.runs, args.seconds)
        jobs = find_recordings([study])
        print(f"study: {args.sessions} sessions x {args.runs} runs x {len(DEVICES)} recordings = {len(jobs)} MCAP "
              f"files, {size / 1e6:.0f} MB, {args.seconds:g} s each; converting to {args.to} "
              f"({os.cpu_count()} cores, shared)")
        base = None
        for label, kw in (("1 worker", {"workers": 1}), ("2 workers", {"workers": 2}), ("dask", None)):
            out = os.path.join(tmp, label.replace(" ", "-"))
            if kw is None:
                from distributed import LocalCluster

                with LocalCluster(n_workers=2, threads_per_worker=1, processes=True, host="127.0.0.1",
                                  scheduler_port=0, dashboard_address=None) as cluster:
                    dt, samples = _convert(jobs, out, args.to, {"scheduler": cluster.scheduler_address})
                label = "dask LocalCluster (2 workers x 1 thread)"
            else:
                dt, samples = _convert(jobs, out, args.to, kw)
            base = base or dt
            print(f"  {label:40} {dt:7.2f} s  {len(jobs) / dt:6.2f} recordings/s  {size / 1e6 / dt:7.1f} MB/s  "
                  f"{samples / dt:12,.0f} samples/s  x{base / dt:.2f}")
    return 0


def _convert(jobs, out: str, fmt: str, kw: dict) -> tuple[float, int]:
    t0 = time.perf_counter()
    outcomes = convert_many(jobs, out, fmt, progress=False, **kw)
    dt = time.perf_counter() - t0
    bad = [o.error for o in outcomes if not o.ok]
    if bad:
        raise RuntimeError(f"{len(bad)} conversions failed: {bad[0]}")
    return dt, sum(o.samples for o in outcomes)


if __name__ == "__main__":
    raise SystemExit(main())
