"""LSL recording benchmark: an EEG-like outlet (1 kHz x 64 channels) recorded by ``handle client lsl``.

``python -m bench.bench_lsl [--seconds 60] [--rate 1000] [--channels 64] [--load N]``
runs, inside a loopback-only network namespace of its own (bench/lsl_netns.py), a
coordinator, ``handle client lsl`` and a simulated outlet (replay/sim_lsl.py), records
one run and prints: samples against rate x duration, drops (the footer's, and gaps in
the outlet's sample index), the CPU the client and the outlet used, and the error of
every sample's ``t_ns`` against the outlet's own stamp of it (its true instant), p50,
p99 and max. ``--load N`` keeps N busy processes running meanwhile.
"""

from __future__ import annotations

import argparse
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np
import psutil

from bench.lsl_netns import LslNamespace, missing_reason
from replay.processes import REPO, BusyProcesses, Proc, free_port, wait_until

SESSION = "bench"


def _cpu(pid: int) -> float:
    t = psutil.Process(pid).cpu_times()
    return t.user + t.system


def run(seconds: float, rate: float, channels: int, drift_ppm: float, load: int) -> dict:
    from importers import load as load_file

    with tempfile.TemporaryDirectory(prefix="bench-lsl-") as tmp, LslNamespace(Path(tmp) / "ns") as ns, \
            BusyProcesses(load):
        ep = f"tcp/127.0.0.1:{free_port()}"
        wrap, procs = ns.guarded([]), []
        epoch = time.time_ns()
        log = open(Path(tmp) / "outlet.log", "wb")
        outlet = ns.popen([sys.executable, "-m", "replay.sim_lsl", "--epoch-ns", str(epoch), "--rate", f"{rate:g}",
                           "--channels", str(channels), "--drift-ppm", str(drift_ppm), "--name", "EEG"],
                          cwd=REPO, stdout=log, stderr=subprocess.STDOUT, env={"PYTHONUNBUFFERED": "1"})
        try:
            wait_until(lambda: b"streaming from" in (Path(tmp) / "outlet.log").read_bytes(), 30, "the outlet")
            server = Proc(["server", "--listen", ep, "--data", f"{tmp}/server", "--session", SESSION],
                          f"{tmp}/server.log", env=ns.env, wrap=wrap)
            procs.append(server)
            server.wait_log("coordinator ready", 30)
            client = Proc(["client", "lsl", "--id", "eeg", "--stream", "name='EEG'", "--connect", ep,
                           "--data", f"{tmp}/eeg"], f"{tmp}/eeg.log", env=ns.env, wrap=wrap)
            procs.append(client)
            client.wait_log("connected, device", 30)

            def operator(*args: str) -> str:
                out = ns.run([sys.executable, "-m", "acq_console.main", *args, "--connect", ep], cwd=REPO,
                             capture_output=True, text=True, timeout=120)
                return out.stdout + out.stderr
            print(operator("run", "start", "--name", "bench", "--at", "+1s").strip())
            cpu0 = (_cpu(client.pid), _cpu(outlet.pid), time.monotonic())
            time.sleep(seconds + 1.0)  # the run's length: a benchmark's clock, nothing waits on an event here
            cpu1 = (_cpu(client.pid), _cpu(outlet.pid), time.monotonic())
            print(operator("run", "stop", "--at", "+0.5s").strip())
        finally:
            for p in reversed(procs):
                p.close()
            outlet.terminate()
            outlet.wait(timeout=10)
            log.close()
        rec = load_file(next(Path(f"{tmp}/eeg/{SESSION}/run-001").glob("*.mcap")))
        s = rec.streams["lsl/eeg"]
        k = s.values[:, 0].astype(np.int64)
        truth = epoch + np.rint(k * (1e9 / rate)).astype(np.int64)
        err = np.abs(s.t_ns - truth) / 1e6
        wall = cpu1[2] - cpu0[2]
        span = (int(s.t_ns[-1]) - int(s.t_ns[0])) / 1e9
        return {"samples": len(s), "expected": int(round(span * rate)) + 1, "footer_dropped": rec.footer.dropped,
                "index_gaps": int((np.diff(k) - 1).clip(0).sum()), "client_cpu_pct": 100 * (cpu1[0] - cpu0[0]) / wall,
                "outlet_cpu_pct": 100 * (cpu1[1] - cpu0[1]) / wall, "err_p50_ms": float(np.median(err)),
                "err_p99_ms": float(np.percentile(err, 99)), "err_max_ms": float(err.max()),
                "fit_bound_max_ms": max((r.error_ns or 0) for r in rec.clock if r.kind == "device") / 1e6}


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="python -m bench.bench_lsl", description=__doc__.split("\n\n")[0])
    p.add_argument("--seconds", type=float, default=60.0)
    p.add_argument("--rate", type=float, default=1000.0)
    p.add_argument("--channels", type=int, default=64)
    p.add_argument("--drift-ppm", type=float, default=0.0, help="the outlet's clock runs this much fast")
    p.add_argument("--load", type=int, default=0, help="busy processes alongside")
    a = p.parse_args(argv)
    reason = missing_reason()
    if reason:
        print(f"bench_lsl: cannot run: {reason}", file=sys.stderr)
        return 1
    r = run(a.seconds, a.rate, a.channels, a.drift_ppm, a.load)
    print(f"LSL {a.rate:g} Hz x {a.channels} ch, {a.seconds:g} s, drift {a.drift_ppm:g} ppm, load {a.load} "
          f"({os.cpu_count()} cores)")
    print(f"  samples {r['samples']} of {r['expected']} (first to last at the nominal rate); "
          f"footer dropped {r['footer_dropped']}, gaps in the outlet's index {r['index_gaps']}")
    print(f"  CPU: client {r['client_cpu_pct']:.1f} % of a core, outlet {r['outlet_cpu_pct']:.1f} %")
    print(f"  t_ns - outlet's stamp: p50 {r['err_p50_ms']:.3f} ms, p99 {r['err_p99_ms']:.3f} ms, "
          f"max {r['err_max_ms']:.3f} ms (device-clock fit bound, largest: {r['fit_bound_max_ms']:.3f} ms)")
    return 0


if __name__ == "__main__":
    sys.exit(main())
