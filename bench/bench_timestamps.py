"""Timestamp error against the true sample instants, per device at its maximum rate.

    python -m bench.bench_timestamps [--seconds 20] [--device NAME] [--drift-ppm 80] [--load 0,2]

Each device's simulator streams at the device's maximum rate (the catalog's
``max_rate_hz``) with its clock drifting ``--drift-ppm`` against the host's,
and notes every sample's true instant (when it was due, before any delay of
writing it); the real driver reads it in a thread that asks for reading
priority (as the client's does; ``--no-priority``: not); the glove with its timestamps on (they
number its records, ``OPTIONS``). Serial simulators run in a child process;
the cube's on python-can's in-process ``virtual`` bus. For every load in
``--load`` (busy processes spinning alongside: 2 loads both cores of a 2-core
machine) it prints, per device, the error of ``t_ns`` (the device clock mapped
to host time) and of ``t_read_ns`` (the read time) against the true instants:
p50, p99 and max of the error minus its median (the constant part is the
link's minimum latency, which ``latency_ns`` in the driver configuration
corrects), plus the median itself, and the machine's load average after each
run. The first second of each run (the fit's warm-up) is included. Under the
table it says what each device's ``t_ns`` is made of: the cube's is no
measurement here (its bus timestamps are set by its simulator).
"""

from __future__ import annotations

import argparse
import multiprocessing as mp
import os
import sys
import threading
import time

import numpy as np

from acq_clients.devices import driver_class
from acq_common.priority import raise_priority
from acq_common.transports import CAN
from bench.bench_drivers import max_rate
from formats.catalog import DEVICES
from replay.simulators import SIMULATORS, devices_on, open_simulator

IN_PROCESS = devices_on(CAN)  # python-can 'virtual' buses are reachable only in-process
SPIN = "while True: pass"
# What each device's t_ns is made of here, printed under the table: a number is only worth
# what the clock behind it is.
CLOCKS = {
    "cyberglove": "t_ns from its sample sequence at the period of ?T, the records numbered by its "
                  "millisecond timestamps (D1, on here: a record lost on the link leaves a gap; "
                  "without them it would shift every later instant until the model restarts)",
    "polhemus": "t_ns from the Liberty's frame count at its update period",
    "rubik": "NOT MEASURED HERE: the cube numbers nothing on the wire, so its t_ns is the bus's "
             "receive timestamp, which on python-can's virtual bus the simulator itself sets to the "
             "wire time (error 0 by construction; samples matched to the nearest true instant); on "
             "SocketCAN it is the kernel's receive time",
    "sensing_can": "t_ns from the can's sample counter at the configured rate",
    "tekscan": "t_ns from the bridge's frame counter at the configured frame period",
}
OPTIONS = {"cyberglove": {"timestamp": True}}  # driver options beyond the simulator's port


def _child(device: str, rate: float, drift: float, conn) -> None:
    sim = open_simulator(device, rate_hz=rate, drift_ppm=drift, keep_truth=True)
    conn.send(sim.driver_config)
    sim.start()
    conn.recv()  # "halt"
    sim.stop_streaming()
    time.sleep(0.1)
    conn.send(list(sim.truth))
    conn.recv()
    sim.stop()


def _busy(n: int) -> list:
    import subprocess

    return [subprocess.Popen([sys.executable, "-c", SPIN]) for _ in range(n)]


def run_device(device: str, seconds: float, drift: float,
               priority: bool = True) -> tuple[np.ndarray, np.ndarray, np.ndarray, int]:
    """(true t, t_ns, t_read_ns) of every sample matched by its counter, and how often the driver
    lost the device (only what came before the first loss is matched: a device restarted by its
    driver counts from 0 again, so its counters no longer name one true instant each)."""
    rate = max_rate(device)
    child = conn = sim = None
    if device in IN_PROCESS:
        sim = open_simulator(device, rate_hz=rate, drift_ppm=drift, keep_truth=True)
        config = sim.driver_config
        sim.start()
    else:
        ctx = mp.get_context("spawn")
        conn, theirs = ctx.Pipe()
        child = ctx.Process(target=_child, args=(device, rate, drift, theirs), daemon=True)
        child.start()
        config = conn.recv()
    dev = driver_class(device)(rate_hz=rate, **config, **OPTIONS.get(device, {}))
    frames: list = []
    stop = threading.Event()

    def read() -> None:
        if priority:
            raise_priority(f"bench {device}")
        while not stop.is_set():
            frames.extend(dev.read(0.05))

    try:
        dev.open()
        dev.start()
        reader = threading.Thread(target=read, daemon=True)
        reader.start()
        time.sleep(seconds)
        if conn is not None:
            conn.send("halt")
            truth = conn.recv()
        else:
            sim.stop()
            truth = list(sim.truth)
        time.sleep(0.3)
        stop.set()
        reader.join()
    finally:
        dev.close()
        if conn is not None:
            conn.send("bye")
            child.join(5)
        elif sim is not None:
            sim.stop()
    losses = [e for e in dev.pop_events() if e["kind"] == "device_lost"]
    if losses:
        frames = [f for f in frames if f.t_ns <= losses[0]["t_ns"]]
        back = next((i for i in range(1, len(truth)) if truth[i][0] <= truth[i - 1][0]), len(truth))
        truth = truth[:back]
    return (*_match(device, truth, frames), len(losses))


def _match(device: str, truth: list, frames: list) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    primary = [f for f in frames if f.stream == frames[0].stream] if frames else []
    t = np.array([f.t_ns for f in primary], dtype=np.int64)
    r = np.array([f.read_ns for f in primary], dtype=np.int64)
    tq = np.array([q for q, _ in truth], dtype=np.int64)
    tt = np.array([x for _, x in truth], dtype=np.int64)
    if device in IN_PROCESS:  # the cube numbers nothing: match each sample to the nearest true instant
        idx = np.clip(np.searchsorted(tt, t), 1, len(tt) - 1)
        idx -= (t - tt[idx - 1]) < (tt[idx] - t)
        return tt[idx], t, r
    seq = np.array([f.seq for f in primary], dtype=np.int64)
    pos = {int(q): i for i, q in enumerate(tq.tolist())}
    keep = np.array([int(q) in pos for q in seq.tolist()], dtype=bool)
    idx = np.array([pos[int(q)] for q in seq[keep].tolist()], dtype=np.int64)
    return tt[idx], t[keep], r[keep]


def _name(device: str) -> str:
    """The device's name in the table; starred where its t_ns is no measurement (see CLOCKS)."""
    return device + ("*" if CLOCKS[device].startswith("NOT MEASURED") else "")


def _stats(err_ns: np.ndarray) -> str:
    med = float(np.median(err_ns))
    dev = np.abs(err_ns - med) / 1e3
    return (f"{np.percentile(dev, 50):7.1f} {np.percentile(dev, 99):8.1f} {dev.max():9.1f} {med / 1e3:8.1f}")


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seconds", type=float, default=20.0, help="seconds per device and load (default 20)")
    ap.add_argument("--device", action="append", choices=sorted(SIMULATORS), help="only this device (repeatable)")
    ap.add_argument("--drift-ppm", type=float, default=80.0, help="simulated device clock drift (default +80 ppm)")
    ap.add_argument("--load", default="0,2", help="busy-process counts to run under, comma separated (default 0,2)")
    ap.add_argument("--no-priority", action="store_true",
                    help="read at normal priority (default: the reading thread asks for nice -10, as clients do)")
    args = ap.parse_args(argv)
    loads = [int(x) for x in args.load.split(",")]
    devices = args.device or sorted(d for d in SIMULATORS if d in DEVICES)  # the camera: bench/bench_camera.py
    print(f"timestamp error vs true instants, us (|error - median|: p50 p99 max; median), "
          f"{args.seconds:g} s per run, drift {args.drift_ppm:+g} ppm")
    print(f"{'device':<12} {'rate':>6} {'load':>4} | {'t_ns p50':>8} {'p99':>8} {'max':>9} {'median':>8} | "
          f"{'read p50':>8} {'p99':>8} {'max':>9} {'median':>8} | {'n':>6} {'loadavg':>7}")
    for load in loads:
        procs = _busy(load)
        try:
            for device in devices:
                true, t, r, losses = run_device(device, args.seconds, args.drift_ppm, not args.no_priority)
                if not len(t):
                    print(f"{device:<12} no samples matched")
                    continue
                print(f"{_name(device):<12} {max_rate(device):6g} {load:4d} | {_stats(t - true)} | {_stats(r - true)} | "
                      f"{len(t):6d} {os.getloadavg()[0]:7.1f}" + (f"  device lost {losses}x: matched up to "
                                                                  f"the first loss" if losses else ""), flush=True)
        finally:
            for p in procs:
                p.kill()
                p.wait()
    print("loadavg: the machine's 1-minute load average after the run (the busy processes and any other work)")
    for device in devices:
        print(f"{_name(device)}: {CLOCKS[device]}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
