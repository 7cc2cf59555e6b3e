"""Live view benchmarks on loopback: latency to Foxglove and to the console, their CPU, drops.

    python -m bench.bench_live [--seconds 20] [--many 32] [--cameras 2] [--skip-lab] [--busy 0]

1. The local lab (five simulated devices, clients in their own processes) records a
   run with ``handle live`` and ``handle console`` attached, each with one viewer: a
   Foxglove-protocol WebSocket client subscribed to every channel, and an event-stream
   reader of the console. Latency = arrival at the viewer minus the sample's ``t_ns``
   (the instant the client stamped it, on the same machine's clock; ``t_ns`` lies the
   device latency before the read, so this is an upper bound of read -> viewer).
2. The same with ``--many`` simulated gloves (100 Hz, clients in a few worker
   processes) and ``--cameras`` camera clients (``handle client camera`` reading
   ``handle simulate camera``, 640 x 480 MJPEG at 30 fps, each in processes of its own).

For each: p50/p99 latency (all streams, and the cameras' pictures alone), each
stream's rate at each viewer counted over its device time (``t_ns``) against its
live rate (the clients' ``--live-hz``, a camera's thumbnails
``formats.camera.thumbnail.LIVE_FRAME_HZ``), CPU (% of one core) of the bridge and the
console processes over the run, and the run's drops and close states as the clients
report them. ``--busy N`` keeps N more processes busy alongside (the tests' loaded
machine: two). The host's speed (an empty Python loop's time, before and after) is printed
with them: a slowed host is told apart from a slower program. Prints numbers; asserts nothing.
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
from collections import defaultdict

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


LIVE_HZ = 30.0  # the clients' live rate (handle client --live-hz default)
RATE_SHARE = 0.9  # a stream reaches a viewer "at its live rate" with this share of it or more


class Viewers:
    """One Foxglove viewer and one console viewer, recording latencies and each stream's
    device-time stamps while ``measuring``."""

    def __init__(self, ws_port: int, http_port: int) -> None:
        self.ws_port, self.http_port = ws_port, http_port
        self.fox: list[int] = []
        self.con: list[int] = []
        self.fox_cam: list[int] = []
        self.con_cam: list[int] = []
        self.fox_t: dict[str, list[int]] = defaultdict(list)  # topic -> t_ns of its messages
        self.con_t: dict[str, list[int]] = defaultdict(list)  # client/stream -> t_ns
        self.fox_status: list[str] = []  # the Foxglove server's status messages (a refused subscription)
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
            topics: dict[int, str] = {}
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
                        topics.update({c["id"]: c["topic"] for c in doc["channels"]})
                        await ws.send(json.dumps({"op": "subscribe", "subscriptions": [
                            {"id": c["id"], "channelId": c["id"]} for c in doc["channels"]]}))
                    elif doc["op"] == "status":
                        self.fox_status.append(doc["message"])
                    continue
                sub, t = struct.unpack_from("<IQ", msg, 1)
                if self.measuring and sub not in log_ids:
                    self.fox.append(now - t)
                    self.fox_t[topics[sub]].append(t)
                    if _picture_topic(topics[sub]):
                        self.fox_cam.append(now - t)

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
                for s in json.loads(line[6:]):
                    self.con.append(now - s["t"])
                    self.con_t[f"{s['c']}/{s['s']}"].append(s["t"])
                    if "jpg" in s:
                        self.con_cam.append(now - s["t"])
        conn.close()


def _picture_topic(topic: str) -> bool:
    """Whether a bridge topic carries a camera's live pictures (the views' picture streams)."""
    from acq_console.views import PICTURE_STREAMS

    return any(topic.endswith(f"/{name}/image") for name in PICTURE_STREAMS)


def _rates(stamps: dict[str, list[int]], picture) -> tuple[list[float], list[float]]:
    """Each stream's received rate over its device time as a share of its live rate: (others, pictures)."""
    from formats.camera.thumbnail import LIVE_FRAME_HZ

    out: tuple[list[float], list[float]] = ([], [])
    for key, t in stamps.items():
        if len(t) < 2:
            continue
        span_s = (max(t) - min(t)) / 1e9
        pic = picture(key)
        out[pic].append((len(t) - 1) / span_s / (LIVE_FRAME_HZ if pic else LIVE_HZ))
    return out


def _print_latency(name: str, lat: list[int], seconds: float) -> None:
    a = np.array(lat) / 1e6
    if len(a):
        print(f"  latency sample -> {name}: p50 {np.percentile(a, 50):.1f} ms, "
              f"p99 {np.percentile(a, 99):.1f} ms ({len(a)} samples, {len(a) / seconds:.0f}/s)")
    else:
        print(f"  latency sample -> {name}: no samples arrived")


def _print_rates(name: str, stamps: dict[str, list[int]], picture) -> None:
    for kind, shares in zip(("streams", "camera streams"), _rates(stamps, picture)):
        if shares:
            a = np.array(shares)
            below = int((a < RATE_SHARE).sum())
            print(f"  {name}, {len(a)} {kind}: rate over device time min {a.min():.0%} / median "
                  f"{np.median(a):.0%} of the live rate; {below} below {RATE_SHARE:.0%}")


def _picture_streams() -> tuple[str, ...]:
    from acq_console.views import PICTURE_STREAMS

    return PICTURE_STREAMS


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
        for name, lat, cam in (("Foxglove viewer", v.fox, v.fox_cam), ("console viewer", v.con, v.con_cam)):
            _print_latency(name, lat, seconds)
            if cam:
                _print_latency(f"{name}, camera pictures", cam, seconds)
        _print_rates("Foxglove", v.fox_t, _picture_topic)
        with open(os.path.join(tmp, "live.log"), encoding="utf-8", errors="replace") as f:
            again = f.read().count("advertised again")
        print(f"  Foxglove server: {len(v.fox_status)} status messages to the viewer {v.fox_status[:3]}; "
              f"the bridge advertised {again} channel(s) again")
        _print_rates("console", v.con_t, lambda key: key.split("/", 1)[1] in _picture_streams())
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


CAMERA_SIZE = "640x480"
CAMERA_FPS = 30


def start_cameras(ep: str, tmp: str, n: int) -> tuple[list[str], list[subprocess.Popen]]:
    """``n`` simulated cameras and their camera clients, each a process of its own."""
    ids, procs = [], []
    for i in range(n):
        cid = f"cam{i:02d}"
        log = os.path.join(tmp, f"sim-{cid}.log")
        sim = _handle(["simulate", "camera", "--rate", str(CAMERA_FPS), "--option", f"size={CAMERA_SIZE}"], log)
        procs.append(sim)
        _play_hardware(sim.pid)
        address = _wait_address(log, sim)
        procs.append(_handle(["client", "camera", "--id", cid, "--connect", ep, "--data", os.path.join(tmp, cid),
                              "--device", address, "--format", "mjpeg", "--size", CAMERA_SIZE,
                              "--fps", str(CAMERA_FPS)], os.path.join(tmp, f"{cid}.log")))
        ids.append(cid)
    return ids, procs


def _play_hardware(pid: int) -> None:
    """A simulated camera's process (all its threads, started later) at the simulators' hardware
    priority: a camera's frames come on time whatever the host does, and the other simulators
    raise theirs too (acq_common/priority.py)."""
    from acq_common.priority import HARDWARE_NICE

    try:
        os.setpriority(os.PRIO_PROCESS, pid, HARDWARE_NICE)
    except OSError as exc:
        print(f"  (the simulated camera runs at normal priority: {exc})")


def _wait_address(log: str, proc: subprocess.Popen) -> str:
    import re

    _wait_log(log, "camera simulator on", proc)
    with open(log, encoding="utf-8") as f:
        m = re.search(r"camera simulator on (tcp://\S+)", f.read())
    assert m, log
    return m.group(1)


def bench_many(tmp: str, n: int, seconds: float, cameras: int = 0, per_worker: int = 8) -> None:
    from acq_common.zenoh_config import ZenohSettings
    from acq_server.coordinator import Coordinator

    ep = f"tcp/127.0.0.1:{_free_port()}"
    workers = []
    cam_procs: list[subprocess.Popen] = []
    with Coordinator(os.path.join(tmp, "many-server"), ZenohSettings(listen=[ep]), session="many") as coord:
        try:
            ids = [f"glove{i:02d}" for i in range(n)]
            cam_ids, cam_procs = start_cameras(ep, tmp, cameras)
            for k in range(0, n, per_worker):
                ready = os.path.join(tmp, f"ready-{k}")
                workers.append((ready, subprocess.Popen(
                    [sys.executable, "-m", "bench.bench_live", "--worker", ep, os.path.join(tmp, "many-clients"),
                     ready, *ids[k:k + per_worker]], stdin=subprocess.PIPE, cwd=REPO,
                    env={**os.environ, "PYTHONPATH": REPO})))
            if not coord.wait_for_clients(ids + cam_ids, timeout=120):
                raise RuntimeError("not every client connected")
            measure(coord, ep, tmp, seconds, f"{n} glove clients" + (f" and {cameras} cameras" if cameras else ""))
        finally:
            for _, w in workers:
                w.stdin.close()
            for _, w in workers:
                w.wait(60)
            for p in cam_procs:
                p.terminate()
            for p in cam_procs:
                p.wait(30)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--seconds", type=float, default=20.0, help="measured seconds of each run")
    ap.add_argument("--many", type=int, default=32, help="clients of the second measurement (0 = skip)")
    ap.add_argument("--cameras", type=int, default=2, help="camera clients beside the --many gloves")
    ap.add_argument("--skip-lab", action="store_true", help="measure only the --many clients")
    ap.add_argument("--busy", type=int, default=0, help="busy processes alongside (2: the tests' loaded machine)")
    ap.add_argument("--worker", nargs="+", help=argparse.SUPPRESS)
    args = ap.parse_args()
    if args.worker:
        ep, data, ready, *ids = args.worker
        return worker(ep, data, ready, ids)
    from replay.processes import HOST_LOOP_STEPS, BusyProcesses, host_loop_s

    print(f"host speed: a {HOST_LOOP_STEPS:.0e}-step Python loop in {host_loop_s():.2f} s (before the busy processes)")
    if args.busy:
        print(f"{args.busy} busy process(es) alongside, {os.cpu_count()} cores")
    with tempfile.TemporaryDirectory(prefix="bench-live-") as tmp, BusyProcesses(args.busy):
        if not args.skip_lab:
            bench_lab(tmp, args.seconds)
        if args.many:
            bench_many(tmp, args.many, args.seconds, args.cameras)
    print(f"host speed after: the loop in {host_loop_s():.2f} s")


if __name__ == "__main__":
    main()
