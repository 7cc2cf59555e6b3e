"""The five-device lab on a loaded machine: every run's coverage, per client.

    python -m bench.bench_loaded_lab [--busy 2] [--runs 2] [--seconds 8] [--repeat 1] [--scenario softness]

Starts ``--busy`` processes that each keep a core busy (``python3 -c 'while True:
pass'``), then records ``--repeat`` demo sessions (the softness scenario drives the
Tekscan pad and the tracker) and prints, for every run and client, the samples against
rate x duration, how late the first and how early the last sample came, the gaps, drops
and the coordinator's verdict. Prints numbers; asserts nothing.

Dated results: docs/results/bench_loaded_lab.md.
"""

from __future__ import annotations

import argparse
import io
import json
import os
import tempfile

from acq_common.folders import MANIFEST
from formats.coverage import summary_line
from replay.demo import run_demo
from replay.processes import BusyProcesses


def print_session(session_dir: str) -> tuple[int, int]:
    """One line per run and client; returns (recordings, complete ones)."""
    with open(os.path.join(session_dir, MANIFEST), encoding="utf-8") as f:
        runs = json.load(f)["runs"]
    total = good = 0
    for run in runs:
        for cid, c in sorted(run["clients"].items()):
            cov = c.get("coverage") or {}
            total += 1
            good += cov.get("verdict") == "complete"
            for name, s in (cov.get("streams") or {}).items():
                late = s.get("late_first_s")
                early = s.get("early_last_s")
                print(f"  run {run['number']}  {cid:<12} {name:<22} {s['count']:>6}/{s.get('expected', '?'):>6}"
                      f"  first +{(late or 0) * 1e3:7.1f} ms  last -{(early or 0) * 1e3:7.1f} ms"
                      f"  drops {c.get('dropped', 0):>4}  lost {s.get('lost_s', 0.0):.3f} s")
            print(f"  run {run['number']}  {cid:<12} {summary_line(cov)}")
    return total, good


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--busy", type=int, default=2, help="busy processes alongside (default 2, one per core here)")
    ap.add_argument("--runs", type=int, default=2, help="runs per session (default 2)")
    ap.add_argument("--seconds", type=float, default=8.0, help="length of each run (default 8)")
    ap.add_argument("--repeat", type=int, default=1, help="sessions to record (default 1)")
    ap.add_argument("--scenario", default="softness", choices=("softness", "grasp"), help="demo scenario")
    ap.add_argument("--out", help="folder for the sessions (default: a temporary folder)")
    args = ap.parse_args(argv)
    base = args.out or tempfile.mkdtemp(prefix="handle-bench-loaded-")
    total = good = 0
    print(f"five-device lab, {args.busy} busy process(es), {os.cpu_count()} cores, "
          f"{args.repeat} session(s) of {args.runs} x {args.seconds:g} s ({args.scenario})")
    with BusyProcesses(args.busy):
        for k in range(args.repeat):
            result = run_demo(os.path.join(base, f"s{k}"), seconds=args.seconds, runs=args.runs, models=False,
                              scenario=args.scenario, out=io.StringIO())
            print(f"session {k + 1}: {result.session_dir}")
            n, g = print_session(result.session_dir)
            total, good = total + n, good + g
    print(f"complete: {good}/{total} recordings")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
