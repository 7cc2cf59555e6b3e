"""Live view benchmarks on loopback: latency to Foxglove and to the console, their CPU, drops.

    python -m bench.bench_live [--seconds 20] [--many 32]

1. The local lab (five simulated devices, clients in their own processes) records a
   run with ``handle live`` and ``handle console`` attached, each with one viewer: a
   Foxglove-protocol WebSocket client subscribed to every channel, and an event-stream
   reader of the console. Latency = arrival at the viewer minus the sample's ``t_ns``
   (the instant the client stamped it, on the same machine's clock; ``t_ns`` lies the
   device latency before the read, so this is an upper bound of read -> viewer).
2. The same with ``--many`` simulated gloves (100 Hz, clients in a few worker
   processes).

For each: p50/p99 latency, CPU (% of one core) of the bridge and the console
processes over the run, and the run's drops and close states as the clients
report them. Prints numbers; asserts nothing.
"""

from __future__ import annotations

import argparse
import asyncio
import http.client
import json
import os
import socket
import struct
import subprocess
import sys
import tempfile
import threading
import time

import numpy as np

REPO = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
sys.path.insert(0, REPO)


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _handle(args: list[str], log_path: str) -> subprocess.Popen:
    env = {**os.environ, "PYTHONPATH": REPO, "PYTHONUNBUFFERED": "1"}
    with open(log_path, "wb") as log:
        return subprocess.Popen([sys.executable, "-m", "acq_console.main", *args], stdout=log,
                                stderr=subprocess.STDOUT, env=env, cwd=REPO)


def _wait_log(path: str, text: str, proc: subprocess.Popen, timeout: float = 30) -> None:
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        with open(path, "rb") as f:
            if text.encode() in f.read():
                return
        if proc.poll() is not None:
            break
        time.sleep(0.05)
    raise RuntimeError(f"{text!r} not in {path}")


class Viewers:
    """One Foxglove viewer and one console viewer, recording latencies while ``measuring``."""

    def __init__(self, ws_port: int, http_port: int) -> None:
        self.ws_port, self.http_port = ws_port, http_port
        self.fox: list[int] = []
        self.con: list[int] = []
        self.measuring = False
        self.stop = threading.Event()
        self.threads = [threading.Thread(target=lambda: asyncio.run(self._fox()), daemon=True),
                        threading.Thread(target=self._console, daemon=True)]

    def __enter__(self):
        for t in self.threads:
            t.start()
        return self

    def __exit__(self, *exc):
        self.stop.set()
        for t in self.threads:
            t.join(10)

    async def _fox(self) -> None:
        import websockets

        async with websockets.connect(f"ws://127.0.0.1:{self.ws_port}", subprotocols=["foxglove.sdk.v1"],
                                      max_size=None) as ws:
            log_ids: set[int] = set()
            while not self.stop.is_set():
                try:
                    msg = await asyncio.wait_for(ws.recv(), 0.5)
                except asyncio.TimeoutError:
                    continue
                now = time.time_ns()
                if isinstance(msg, str):
                    doc = json.loads(msg)
                    if doc["op"] == "advertise":
                        log_ids |= {c["id"] for c in doc["channels"] if c["topic"] == "/handle/log"}
                        await ws.send(json.dumps({"op": "subscribe", "subscriptions": [
                            {"id": c["id"], "channelId": c["id"]} for c in doc["channels"]]}))
                    continue
                sub, t = struct.unpack_from("<IQ", msg, 1)
                if self.measuring and sub not in log_ids:
                    self.fox.append(now - t)

    def _console(self) -> None:
        conn = http.client.HTTPConnection("127.0.0.1", self.http_port, timeout=5)
        conn.request("GET", "/api/events")
        resp = conn.getresponse()
        event = ""
        while not self.stop.is_set():
            line = resp.readline()
            if not line:
                break
            now = time.time_ns()
            line = line.decode().rstrip("\n")
            if line.startswith("event: "):
                event = line[7:]
            elif line.startswith("data: ") and event == "live" and self.measuring:
                self.con.extend(now - s["t"] for s in json.loads(line[6:]))
        conn.close()


def _cpu(p) -> float:
    t = p.cpu_times()
    return t.user + t.system


def measure(coord, endpoint: str, tmp: str, seconds: float, label: str) -> None:
    import psutil

    ws_port, http_port = _free_port(), _free_port()
    live = _handle(["live", "--connect", endpoint, "--foxglove", f"127.0.0.1:{ws_port}"], os.path.join(tmp, "live.log"))
    con = _handle(["console", "--connect", endpoint, "--http", f"127.0.0.1:{http_port}"],
                  os.path.join(tmp, "console.log"))
    try:
        _wait_log(os.path.join(tmp, "live.log"), "live view for Foxglove", live)
        _wait_log(os.path.join(tmp, "console.log"), "operator console on", con)
        with Viewers(ws_port, http_port) as v:
            started = coord.run_start(name="live-bench", at_s=1.0)
            time.sleep(2.0)  # streams up, channels advertised
            procs = {"bridge": psutil.Process(live.pid), "console": psutil.Process(con.pid)}
            c0, t0 = {k: _cpu(p) for k, p in procs.items()}, time.monotonic()
            v.measuring = True
            time.sleep(seconds)
            v.measuring = False
            cpu = {k: 100 * (_cpu(p) - c0[k]) / (time.monotonic() - t0) for k, p in procs.items()}
            stopped = coord.run_stop(at_s=0.3)
        n = len(started["clients"])
        print(f"{label}: {n} clients, {seconds:g} s measured")
        for name, lat in (("Foxglove", v.fox), ("console", v.con)):
            a = np.array(lat) / 1e6
            if len(a):
                print(f"  latency sample -> {name} viewer: p50 {np.percentile(a, 50):.1f} ms, "
                      f"p99 {np.percentile(a, 99):.1f} ms ({len(a)} samples, {len(a) / seconds:.0f}/s)")
            else:
                print(f"  latency sample -> {name} viewer: no samples arrived")
        print(f"  CPU: bridge {cpu['bridge']:.1f} %, console {cpu['console']:.1f} % of one core")
        clients = stopped["clients"]
        dropped = sum(c.get("dropped") or 0 for c in clients.values())
        unclean = {c: r.get("closed") or r.get("error") for c, r in clients.items() if r.get("closed") != "clean"}
        written = sum(sum(s["count"] for s in (r.get("counts") or {}).values()) for r in clients.values())
        print(f"  recording: {written} samples written, {dropped} dropped, "
              f"{'all closed clean' if not unclean else 'not clean: ' + str(unclean)}")
    finally:
        for p in (live, con):
            p.terminate()
            try:
                p.wait(20)
            except subprocess.TimeoutExpired:
                p.kill()
                p.wait()


def bench_lab(tmp: str, seconds: float) -> None:
    from replay.lab import LocalLab

    with LocalLab(os.path.join(tmp, "lab"), session="live-bench") as lab:
        measure(lab.coordinator, lab.endpoint, tmp, seconds, "five-device lab")


def worker(ep: str, data: str, ready_file: str, ids: list[str]) -> None:
    """Run several glove clients (each with its simulator) in this process until stdin closes."""
    from replay.workers import serve_glove_clients

    serve_glove_clients(ep, data, ids, ready_file, rate_hz=100)


def bench_many(tmp: str, n: int, seconds: float, per_worker: int = 8) -> None:
    from acq_common.zenoh_config import ZenohSettings
    from acq_server.coordinator import Coordinator

    ep = f"tcp/127.0.0.1:{_free_port()}"
    workers = []
    with Coordinator(os.path.join(tmp, "many-server"), ZenohSettings(listen=[ep]), session="many") as coord:
        try:
            ids = [f"glove{i:02d}" for i in range(n)]
            for k in range(0, n, per_worker):
                ready = os.path.join(tmp, f"ready-{k}")
                workers.append((ready, subprocess.Popen(
                    [sys.executable, "-m", "bench.bench_live", "--worker", ep, os.path.join(tmp, "many-clients"),
                     ready, *ids[k:k + per_worker]], stdin=subprocess.PIPE, cwd=REPO,
                    env={**os.environ, "PYTHONPATH": REPO})))
            if not coord.wait_for_clients(ids, timeout=120):
                raise RuntimeError("not every client connected")
            measure(coord, ep, tmp, seconds, f"{n} glove clients")
        finally:
            for _, w in workers:
                w.stdin.close()
            for _, w in workers:
                w.wait(60)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--seconds", type=float, default=20.0, help="measured seconds of each run")
    ap.add_argument("--many", type=int, default=32, help="clients of the second measurement (0 = skip)")
    ap.add_argument("--worker", nargs="+", help=argparse.SUPPRESS)
    args = ap.parse_args()
    if args.worker:
        ep, data, ready, *ids = args.worker
        return worker(ep, data, ready, ids)
    with tempfile.TemporaryDirectory(prefix="bench-live-") as tmp:
        bench_lab(tmp, args.seconds)
        if args.many:
            bench_many(tmp, args.many, args.seconds)


if __name__ == "__main__":
    main()
