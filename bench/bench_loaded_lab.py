"""The five-device lab on a loaded machine: every run's coverage, per client.

    python -m bench.bench_loaded_lab [--busy 2] [--runs 2] [--seconds 8] [--repeat 1] [--scenario softness]

Starts ``--busy`` processes that each keep a core busy (``python3 -c 'while True:
pass'``), then records ``--repeat`` demo sessions (the softness scenario drives the
Tekscan pad and the tracker) and prints, for every run and client, the samples against
rate x duration, how late the first and how early the last sample came, the gaps, drops
and the coordinator's verdict. Prints numbers; asserts nothing.

Measured (2 cores, 2 busy processes, 2 sessions of 2 x 8 s, softness scenario):

- with the machine otherwise quiet (load average 4-8): 20/20 recordings complete, no
  drops; Tekscan 3999-4001 of 4000 samples, first sample 0.0-1.4 ms after the start, last
  1.0-1.7 ms before the stop; Liberty 1913-1946 of 1920; glove, cube, can 799-801 of 800;
  every first sample within 8.3 ms of the start, every last within 10.3 ms of the stop.
- with other labs' test runs on the machine as well (load average 17-30, once 107-191):
  11/20 and 11/20 complete; every incomplete one named, mostly time gaps of 0.25-1.2 s
  and counts 2-16 % short on the driver-numbered streams (simulators and clients starved
  alike), twice drops (Tekscan 67 and 125, Liberty 26); once a Tekscan client whose port
  never answered a session long (`no reply to 'STOP' within 1 s`, the message of the
  demo's original loss). That last one and the demo's loss came from sharing ptys: a
  client of an earlier test, still reopening its vanished pty every second, opened the
  number the system had given to the new simulator, took part of its bytes and sent it
  its own commands (a glove of the next test ran at that client's 50 Hz). Ports are now
  opened exclusively (acq_clients.devices.ports.open_serial), and the lab's simulated
  units have serial numbers of their own, so such a client is refused.
"""

from __future__ import annotations

import argparse
import io
import json
import os
import tempfile

from acq_common.layout import MANIFEST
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
