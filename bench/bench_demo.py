"""Demo and replay benchmark: CPU and memory of the whole local lab while it records,
then a replay of that session at --speed 10 with the check (the whole session at
once, with the CPU of every process while it plays), and each device on its own.

    python -m bench.bench_demo [--seconds 30] [--speed 10] [--out DIR]

Prints numbers; asserts nothing about time.
"""

from __future__ import annotations

import argparse
import io
import os
import tempfile
import threading
import time

import psutil


class TreeSampler:
    """Samples CPU (percent of one core) and RSS of this process and all its children."""

    def __init__(self, period_s: float = 0.5) -> None:
        self.period_s = period_s
        self.samples: list[tuple[float, float, dict[str, float]]] = []  # (cpu %, rss MB, per-name cpu)
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, daemon=True)
        self._procs: dict[int, psutil.Process] = {}
        self._labels: dict[int, str] = {}  # read once per process: the sampler must stay light

    def _tree(self) -> list[psutil.Process]:
        me = psutil.Process()
        found = [me, *me.children(recursive=True)]
        for p in found:
            self._procs.setdefault(p.pid, p)
        return [self._procs[p.pid] for p in found]

    def _run(self) -> None:
        for p in self._tree():
            p.cpu_percent(None)
        while not self._stop.wait(self.period_s):
            cpu, rss, per = 0.0, 0.0, {}
            for p in self._tree():
                try:
                    c = p.cpu_percent(None)
                    cpu += c
                    rss += p.memory_info().rss / 2**20
                    name = self._labels.setdefault(p.pid, _label(p))
                    per[name] = per.get(name, 0.0) + c
                except psutil.NoSuchProcess:
                    continue
            self.samples.append((cpu, rss, per))

    def __enter__(self) -> "TreeSampler":
        self._thread.start()
        return self

    def __exit__(self, *exc) -> None:
        self._stop.set()
        self._thread.join()


def _label(p: psutil.Process) -> str:
    try:
        cmd = p.cmdline()
    except psutil.Error:
        return "?"
    if "client" in cmd:
        return "client " + cmd[cmd.index("client") + 1]
    if "replay.sim_host" in cmd:
        return "simulator " + cmd[cmd.index("replay.sim_host") + 1]
    if "replay.can_host" in cmd:
        return cmd[cmd.index("replay.can_host") + 1] + " simulator + client (virtual bus)"
    return "lab process (coordinator)"


def print_usage(title: str, sampler: "TreeSampler") -> None:
    steady = sampler.samples[2:] or sampler.samples
    cpu = [s[0] for s in steady]
    rss = [s[1] for s in steady]
    print(f"\n{title}, {len(steady)} samples of the process tree:")
    print(f"  total CPU: mean {sum(cpu) / len(cpu):.1f} % of one core, max {max(cpu):.1f} %  (machine: {psutil.cpu_count()} cores)")
    print(f"  total RSS: mean {sum(rss) / len(rss):.0f} MB, max {max(rss):.0f} MB")
    for n in sorted({n for s in steady for n in s[2]}):
        vals = [s[2].get(n, 0.0) for s in steady]
        print(f"    {n:<55} CPU {sum(vals) / len(vals):5.1f} %")


def bench_recording(out_dir: str, seconds: float) -> str:
    from replay.lab import LocalLab

    with LocalLab(out_dir) as lab:
        with TreeSampler() as sampler:
            lab.record(seconds, name="bench")
        lab.collect()
        session = lab.session_dir
        bus = lab.can_bus_used
    print_usage(f"local lab recording {seconds:g} s (CAN devices on {bus})", sampler)
    return session


def bench_replay(session: str, out_dir: str, speed: float) -> None:
    from replay.session_replay import format_checks, replay_session

    t0 = time.monotonic()
    with TreeSampler() as sampler:
        result = replay_session(session, out_dir, speed=speed, check=True, out=io.StringIO())
    took = time.monotonic() - t0
    print_usage(f"replay at speed {speed:g} (loading and checking included)", sampler)
    print(f"\nreplay at speed {speed:g}: {took:.1f} s wall, check {'passed' if result.ok else 'FAILED'}")
    print(format_checks(result.checks))
    for c in result.checks:
        for p in c.problems:
            print(f"  difference: {p}")


def bench_replay_per_device(session: str, out_dir: str, speed: float) -> None:
    """Each client's file replayed on its own: what one device sustains at ``speed``."""
    import glob
    import shutil

    from replay.session_replay import replay_session

    print(f"\nreplay at speed {speed:g}, one device at a time:")
    for path in sorted(glob.glob(os.path.join(session, "run-001", "*.mcap"))):
        client = os.path.splitext(os.path.basename(path))[0]
        src = os.path.join(out_dir, client, "src", "run-001")
        os.makedirs(src)
        shutil.copy(path, src)
        result = replay_session(src, os.path.join(out_dir, client, "out"), speed=speed, check=True,
                                out=io.StringIO())
        worst = max(result.checks, key=lambda c: c.timing_p99_ms or 0.0)
        timing = (f"timing p99 {worst.timing_p99_ms:.3f} ms, max {worst.timing_max_ms:.3f} ms"
                  if worst.timing_p99_ms is not None else "no timing (too few samples)")
        print(f"  {client:<12} {'passed' if result.ok else 'FAILED'}  samples {worst.replayed}/{worst.original}  "
              f"values {'same' if all(c.values_equal for c in result.checks) else 'DIFF'}  {timing}")


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--seconds", type=float, default=30.0, help="length of the recorded run (default 30)")
    ap.add_argument("--speed", type=float, default=10.0, help="replay speed (default 10)")
    ap.add_argument("--out", help="folder for the sessions (default: a temporary folder)")
    args = ap.parse_args(argv)
    base = args.out or tempfile.mkdtemp(prefix="handle-bench-demo-")
    session = bench_recording(os.path.join(base, "record"), args.seconds)
    bench_replay(session, os.path.join(base, "replay"), args.speed)
    bench_replay_per_device(session, os.path.join(base, "replay-each"), args.speed)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
