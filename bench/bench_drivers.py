"""Driver throughput, drops, CPU and timestamp jitter against each device's simulator.

    python -m bench.bench_drivers [--seconds 60] [--device NAME]

For every device in ``replay.simulators.SIMULATORS`` (devices whose modules do
not exist yet are skipped) the simulator streams at the device's maximum rate
(the catalog's ``max_rate_hz``) and the real driver reads it for N seconds.
Serial simulators run in a child process, so the driver's process holds only
the driver; CAN simulators on python-can's in-process ``virtual`` bus share
the process (in their own thread). Printed per device:

- sustained rate of the primary stream (frames / s of reading);
- drops: records the simulator sent that never arrived, and the driver's own
  sequence-gap count (both must be zero);
- driver CPU: CPU time of the reading thread (and of the whole process for
  child-process simulators) per second of wall time, and the reading thread's per
  frame of the primary stream (µs);
- jitter: ``t_ns`` minus the simulator's send time per record, p50 / p99 /
  max (drivers that back-date packets read together, or use bus arrival
  stamps, can show small negative values).
"""

from __future__ import annotations

import argparse
import importlib
import multiprocessing as mp
import os
import resource
import sys
import time
from dataclasses import dataclass

import numpy as np

from acq_clients.devices import driver_class
from acq_common.transports import CAN
from formats.catalog import DEVICES, device_streams
from replay.simulators import SIMULATORS, devices_on, open_simulator

IN_PROCESS = devices_on(CAN)  # python-can 'virtual' buses are reachable only in-process


def max_rate(device: str) -> float:
    return max(s.max_rate_hz for s in device_streams(device))


# -- simulator hosts -------------------------------------------------------------
def _child(device: str, rate: float, conn) -> None:
    sim = open_simulator(device, rate_hz=rate, keep_send_times=True)
    conn.send(sim.driver_config)
    sim.start()
    base = 0
    while True:
        msg = conn.recv()
        if msg == "mark":
            base = len(sim.sent_ns)
            conn.send(base)
        elif msg == "halt":
            _halt(sim)
            time.sleep(0.1)  # a record already due when streaming stopped still goes out
            conn.send(sim.sent_ns[base:])
        else:
            sim.stop()
            conn.send("bye")
            return


def _halt(sim) -> None:
    if hasattr(sim, "stop_streaming"):
        sim.stop_streaming()
    else:
        sim.stop()


class ChildSim:
    """A simulator in a child process, driven over a pipe."""

    def __init__(self, device: str, rate: float) -> None:
        ctx = mp.get_context("spawn")
        self.conn, child = ctx.Pipe()
        self.proc = ctx.Process(target=_child, args=(device, rate, child), daemon=True)
        self.proc.start()
        if not self.conn.poll(30):
            raise RuntimeError(f"{device} simulator did not start")
        self.driver_config = self.conn.recv()

    def mark(self) -> None:
        self.conn.send("mark")
        self.conn.recv()

    def halt(self) -> list[int]:
        self.conn.send("halt")
        return self.conn.recv()

    def close(self) -> None:
        try:
            self.conn.send("quit")
            self.conn.poll(10) and self.conn.recv()
        finally:
            self.proc.join(10)
            if self.proc.is_alive():
                self.proc.kill()
                self.proc.join()


class LocalSim:
    """A simulator in this process (its own thread)."""

    def __init__(self, device: str, rate: float) -> None:
        self.sim = open_simulator(device, rate_hz=rate, keep_send_times=True)
        self.driver_config = self.sim.driver_config
        self.sim.start()
        self.base = 0

    def mark(self) -> None:
        self.base = len(self.sim.sent_ns)

    def halt(self) -> list[int]:
        _halt(self.sim)
        time.sleep(0.1)  # a record already due when streaming stopped still goes out
        return list(self.sim.sent_ns[self.base :])

    def close(self) -> None:
        self.sim.stop()


# -- measuring ----------------------------------------------------------------------
@dataclass
class Result:
    device: str
    target_hz: float
    rate_hz: float
    frames: int
    sent: int
    missing: int
    seq_drops: int
    parse_errors: int
    cpu_thread: float
    cpu_process: float | None
    cpu_per_frame_us: float  # reading thread CPU per frame of the primary stream
    jitter_ms: tuple[float, float, float]
    matched: str

    def line(self) -> str:
        p50, p99, mx = self.jitter_ms
        proc = f"{100 * self.cpu_process:5.1f}%" if self.cpu_process is not None else "   n/a"
        return (f"{self.device:12s} {self.target_hz:7.0f} {self.rate_hz:9.2f} {self.frames:8d} {self.sent:8d} "
                f"{self.missing:5d} {self.seq_drops:5d} {self.parse_errors:5d} {100 * self.cpu_thread:6.1f}% {proc} "
                f"{self.cpu_per_frame_us:7.1f} "
                f"{p50:8.3f} {p99:8.3f} {mx:8.3f} {self.matched}")


HEADER = (f"{'device':12s} {'max Hz':>7s} {'got Hz':>9s} {'frames':>8s} {'sent':>8s} {'miss':>5s} {'gaps':>5s} "
          f"{'perr':>5s} {'cpu thr':>7s} {'cpu prc':>6s} {'us/frm':>7s} {'p50 ms':>8s} {'p99 ms':>8s} {'max ms':>8s} "
          "match")


def align(t_ns: np.ndarray, sent: np.ndarray, by_index: bool) -> np.ndarray:
    """Latency of each received frame: ``t_ns`` minus the send time of its record.

    ``by_index``: frame i is record i after the mark (taken just before the
    driver's start command, when streaming starts on that command and nothing
    was lost: exact). Otherwise each frame is matched to the latest record
    sent nearest to it (right while latency stays under half a period).
    """
    if by_index:
        n = min(len(t_ns), len(sent))
        return (t_ns[:n] - sent[:n]).astype(np.float64)
    if not len(sent):
        return np.array([])
    right = np.clip(np.searchsorted(sent, t_ns), 0, len(sent) - 1)
    left = np.clip(right - 1, 0, len(sent) - 1)
    d_left, d_right = t_ns - sent[left], t_ns - sent[right]
    return np.where(np.abs(d_left) <= np.abs(d_right), d_left, d_right).astype(np.float64)


def bench_device(device: str, seconds: float) -> Result:
    rate = max_rate(device)
    host = LocalSim(device, rate) if device in IN_PROCESS else ChildSim(device, rate)
    dev = driver_class(device)(**host.driver_config, rate_hz=rate)
    try:
        dev.open()
        primary = dev.streams[0]
        host.mark()
        times: list[int] = []
        dev.start()
        cpu0, ru0, t0 = time.thread_time(), resource.getrusage(resource.RUSAGE_SELF), time.monotonic()
        end = t0 + seconds
        while time.monotonic() < end:
            times += [f.t_ns for f in dev.read(0.1) if f.stream == primary]
        wall = time.monotonic() - t0
        cpu, ru1 = time.thread_time() - cpu0, resource.getrusage(resource.RUSAGE_SELF)
        n_window = len(times)
        sent = np.array(host.halt(), dtype=np.int64)
        drain_end = time.monotonic() + 1.0
        while time.monotonic() < drain_end:
            times += [f.t_ns for f in dev.read(0.1) if f.stream == primary]
        dev.stop()
    finally:
        dev.close()
        host.close()
    t = np.array(times, dtype=np.int64)
    missing = max(0, len(sent) - len(t))
    by_index = device not in IN_PROCESS and not missing and not dev.stats.dropped
    d = align(t[: max(0, n_window - 3)], sent, by_index)  # frames read after the halt waited for it
    q = np.percentile(d, [50, 99, 100]) / 1e6 if len(d) else (np.nan,) * 3
    proc_cpu = None
    if device not in IN_PROCESS:
        proc_cpu = ((ru1.ru_utime - ru0.ru_utime) + (ru1.ru_stime - ru0.ru_stime)) / wall
    return Result(
        device=device, target_hz=rate, rate_hz=n_window / wall, frames=len(t), sent=len(sent),
        missing=missing, seq_drops=dev.stats.dropped, parse_errors=dev.stats.parse_errors,
        cpu_thread=cpu / wall, cpu_process=proc_cpu, cpu_per_frame_us=1e6 * cpu / max(1, n_window),
        jitter_ms=tuple(q), matched="index" if by_index else "nearest",
    )


def available(device: str) -> bool:
    module = SIMULATORS[device][0]
    try:
        importlib.import_module(module)
    except ModuleNotFoundError as exc:
        if exc.name == module:
            return False
        raise
    return True


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--seconds", type=float, default=60.0, help="reading time per device (default 60)")
    parser.add_argument("--device", choices=sorted(SIMULATORS), action="append",
                        help="only this device (repeatable; default: all in the simulator table)")
    args = parser.parse_args(argv)
    devices = args.device or [d for d in SIMULATORS if d in DEVICES]  # the camera: bench/bench_camera.py
    load = ", ".join(f"{x:.1f}" for x in os.getloadavg())
    print(f"driver benchmark, {args.seconds:g} s per device, simulator at the catalog's max rate; "
          f"{os.cpu_count()} CPUs, load average {load}")
    print(HEADER)
    failed = False
    for device in devices:
        if not available(device):
            print(f"{device:12s} skipped: simulator module {SIMULATORS[device][0]} does not exist yet")
            continue
        try:
            r = bench_device(device, args.seconds)
        except Exception as exc:  # one broken driver must not hide the others' numbers
            print(f"{device:12s} failed: {type(exc).__name__}: {exc}", flush=True)
            failed = True
            continue
        print(r.line(), flush=True)
        failed |= bool(r.missing or r.seq_drops)
    print("columns: miss = sent but never received; gaps = driver's sequence-gap drops; perr = parse errors; "
          "cpu thr = reading thread, cpu prc = whole driver process (n/a: simulator in-process); "
          "us/frm = reading thread CPU per frame of the primary stream; "
          "jitter = t_ns - send time of the frame's record; match = how frames were paired with sent records "
          "(index: k-th after start; nearest: record sent nearest in time)")
    return 1 if failed else 0


if __name__ == "__main__":
    sys.exit(main())
