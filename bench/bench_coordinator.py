"""Coordinator benchmarks on loopback: command round trip, scheduled-start spread, 32 clients.

    python -m bench.bench_coordinator [--pings 2000] [--spread-clients 8] [--load-clients 32 128 256]

1. Command round trip: ``ping`` from the coordinator to a client process, p50/p99.
2. Scheduled start over N client processes (simulated gloves at 150 Hz on ptys):
   first sample of each file minus the scheduled start (coordinator clock), and
   how much the clients' start instants differ once mapped to the coordinator clock.
3. A coordinator process with M clients (in a few worker processes; 32, 128, 256 by
   default): its CPU and memory, and the worker processes' CPU, idle, during run start,
   during the run and during run stop; the run start/stop command times, when the start
   commands' replies arrived against the scheduled instant, and the first sample of
   every file against it: in truth (the simulated gloves note the true instant of each
   record; a file must begin with its glove's first sample at or after the instant), and
   as stamped (on this machine's one clock, and as the lab would judge it: client stamp +
   its measured offset), with the first stamps' errors against the truth; and whether the
   scheduled start held (``--load-runs K``: K runs one after the other, and in how many).
   These clients' gloves stream at ``--load-rate`` (10 Hz by default, not the glove's
   100): this part measures the command fan-out of hundreds of clients on one 2-core
   machine, where in a lab each client has a computer of its own. The recording cost of
   a client at its device's full rate is measured by ``bench_loaded_lab`` and the
   client benchmarks, not here. A worker's simulated gloves run in a process of their own
   (``--load-gloves own``, the default; ``worker`` puts them in the client worker), served
   by one thread (``acq_wire.streaming.SimulatorGroup``), their streams on one grid, that
   thread in the real-time class where allowed: a real device's timing depends neither on
   its client nor on the host's load (docs/results/bench_coordinator.md has what each
   hosting gave). ``--load-sessions worker`` is another such hosting
   choice: the clients of a worker process share one Zenoh session (each still has its
   own liveliness token, queryables and publishers; no access control here, so one
   identity is no loss), as a lab's clients, each alone on its computer, never would.
   The default is a session per client. The clients that did not start are counted by
   the reason the coordinator gave.
4. The fan-out alone: ``start`` to N device-less responders (each its own Zenoh
   session, a few per process), all sent at once with one deadline (what the
   coordinator does) against one blocking call per thread on 32 threads (what it did).

Prints numbers; asserts nothing. Dated results: docs/results/bench_coordinator.md.
"""

from __future__ import annotations

import argparse
import os
import re
import subprocess
import sys
import tempfile
import time
from collections import Counter

import numpy as np

REPO = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
sys.path.insert(0, REPO)

from replay.processes import Proc, endpoint  # noqa: E402


def _settings(**kw):
    from acq_common.zenoh_config import ZenohSettings

    return ZenohSettings(**kw)


def _client_proc(tmp, ep, cid, port, rate, extra: list[str] = ()) -> Proc:
    p = Proc(["client", "cyberglove", "--id", cid, "--connect", ep, "--data", os.path.join(tmp, cid),
              "--port", port, "--rate", str(rate), "--probe-period", "1", *extra], os.path.join(tmp, f"{cid}.log"))
    return p


def _secured(tmp: str, ep: str, cid: str):
    """Password logins and roles (access control on): the server settings and the client's options."""
    from acq_server.credentials import add_user

    creds = os.path.join(tmp, "creds")
    out = add_user(creds, cid, "client")
    settings = _settings(listen=[ep], dictionary_file=out["users"], roles_file=out["roles"])
    return settings, ["--user", cid, "--password-file", out["password_file"]]


def bench_round_trip(tmp: str, pings: int, secure: bool = False) -> None:
    from acq_server.coordinator import Coordinator
    from replay.simulators import open_simulator

    ep = endpoint()
    sim = open_simulator("cyberglove", rate_hz=100).start()
    settings, extra = _secured(tmp, ep, "rt") if secure else (_settings(listen=[ep]), [])
    with Coordinator(os.path.join(tmp, "rt-server"), settings, session="rt") as coord:
        p = _client_proc(tmp, ep, "rt", sim.driver_config["port"], 100, extra)
        try:
            coord.wait_for_clients(["rt"], 30)
            for _ in range(50):
                coord.call("rt", "ping")
            lat = []
            for _ in range(pings):
                t = time.perf_counter_ns()
                coord.call("rt", "ping")
                lat.append(time.perf_counter_ns() - t)
            lat_us = np.array(lat) / 1e3
            print(f"command round trip (ping, {pings} calls{', access control on' if secure else ''}): p50 {np.percentile(lat_us, 50):.0f} us, "
                  f"p99 {np.percentile(lat_us, 99):.0f} us, max {lat_us.max():.0f} us")
        finally:
            p.close()
            sim.stop()


def bench_spread(tmp: str, n: int, runs: int) -> None:
    from acq_server.coordinator import Coordinator
    from importers import load
    from replay.simulators import open_simulator

    rate = 150.0
    ep = endpoint()
    sims = [open_simulator("cyberglove", rate_hz=rate).start() for _ in range(n)]
    procs = []
    with Coordinator(os.path.join(tmp, "sp-server"), _settings(listen=[ep]), session="sp") as coord:
        try:
            ids = [f"g{i}" for i in range(n)]
            procs = [_client_proc(tmp, ep, cid, s.driver_config["port"], rate) for cid, s in zip(ids, sims)]
            coord.wait_for_clients(ids, 60)
            coord.registry.wait(lambda c: all((c[i].status or {}).get("clock") for i in ids), 30)
            first_lag, errors = [], []
            for _ in range(runs):
                res = coord.run_start(at_s=0.5)
                at = res["at_ns"]
                time.sleep(1.0)
                stop = coord.run_stop(at_s=0.3)
                for cid in ids:
                    path = os.path.join(tmp, cid, "sp", f"run-{res['run']:03d}", f"{cid}.mcap")
                    t0 = int(load(path).streams["cyberglove/joints"].t_ns[0])
                    clock = stop["clients"][cid].get("clock") or {}
                    first_lag.append((t0 + (clock.get("offset_ns") or 0) - at) / 1e6)
                    errors.append((clock.get("error_ns") or 0) / 1e3)
            lag = np.array(first_lag)
            print(f"scheduled start, {n} clients at {rate:g} Hz, {runs} runs: first sample - scheduled start "
                  f"min {lag.min():.2f} ms, median {np.median(lag):.2f} ms, max {lag.max():.2f} ms "
                  f"(one sample period = {1e3 / rate:.2f} ms; never before the start: {bool((lag >= 0).all())})")
            print(f"  clock offset error bound (delay/2) of the clients: median {np.median(errors):.0f} us, "
                  f"max {max(errors):.0f} us")
        finally:
            for p in procs:
                p.close()
            for s in sims:
                s.stop()


def worker(ep: str, data: str, ids: list[str], ready_file: str, rate_hz: float, shared: bool,
           ports_file: str) -> None:
    """Run several clients in this process until stdin closes: with their glove simulators, or
    on the gloves a glove worker simulates (``ports_file``, its ports: not ``-``)."""
    import json

    from replay.workers import serve_glove_clients

    ports = None
    if ports_file != "-":
        with open(ports_file) as f:
            ports = json.load(f)
    serve_glove_clients(ep, data, ids, ready_file, rate_hz=rate_hz, live_hz=2, still=True, shared_session=shared,
                        keep_truth=True, ports=ports)


def glove_worker(ports_file: str, rate_hz: float, ids: list[str]) -> None:
    """Simulate the gloves of a client worker in a process of their own until stdin closes."""
    from replay.workers import serve_gloves

    serve_gloves(ids, ports_file, rate_hz=rate_hz, still=True, keep_truth=True)


def stub_worker(ep: str, ready_file: str, ids: list[str]) -> None:
    """Answer ``start`` for each id at once, each on its own Zenoh session (a client without a device)."""
    import zenoh

    from acq_common import messages

    keys = messages.Keys()
    sessions, qs = [], []
    for cid in ids:
        z = zenoh.open(_settings(connect=[ep]).client_config())
        sessions.append(z)
        qs.append(z.declare_queryable(keys.client_cmd(cid), lambda q, cid=cid: messages.serve(
            q, lambda msg: messages.ok(id=cid, client_ns=time.time_ns()), ("start",))))
    open(ready_file, "w").close()
    sys.stdin.read()
    for q in qs:
        q.undeclare()
    for z in sessions:
        z.close()


def bench_fanout(tmp: str, n: int, per_worker: int = 64, rounds: int = 5) -> None:
    """The coordinator's fan-out alone: ``start`` to ``n`` device-less responders, all at once vs 32 threads."""
    from concurrent.futures import ThreadPoolExecutor

    import zenoh

    from acq_common import messages

    ep = endpoint()
    ids = [f"f{i:03d}" for i in range(n)]
    keys = messages.Keys()
    workers = []
    with zenoh.open(_settings(listen=[ep]).router_config()) as z:
        try:
            for k in range(0, n, per_worker):
                ready = os.path.join(tmp, f"fan-{n}-{k}")
                workers.append((subprocess.Popen(
                    [sys.executable, "-m", "bench.bench_coordinator", "--stub-worker", ep, ready, *ids[k:k + per_worker]],
                    cwd=REPO, stdin=subprocess.PIPE, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL), ready))
            deadline = time.monotonic() + 120
            while not all(os.path.exists(r) for _, r in workers) and time.monotonic() < deadline:
                time.sleep(0.2)
            cmd = {c: keys.client_cmd(c) for c in ids}
            messages.call_many(z, cmd, "start", timeout=10)  # routes and sessions warm
            at_once, threaded, arrive = [], [], []
            for _ in range(rounds):
                t0 = time.time_ns()
                got = {}
                res = messages.call_many(z, cmd, "start", timeout=10, on_result=lambda c, r: got.setdefault(c, time.time_ns()))
                at_once.append((time.time_ns() - t0) / 1e6)
                arrive.append((max(got.values()) - min(got.values())) / 1e6)
                assert all(not isinstance(r, Exception) for r in res.values()), "a responder failed"
                with ThreadPoolExecutor(32) as pool:
                    t0 = time.time_ns()
                    list(pool.map(lambda c: messages.call(z, cmd[c], "start", timeout=10), ids))
                    threaded.append((time.time_ns() - t0) / 1e6)
            print(f"fan-out of 'start' to {n} device-less responders ({len(workers)} processes), {rounds} rounds: "
                  f"all at once (call_many) median {np.median(at_once):.0f} ms, max {max(at_once):.0f} ms "
                  f"(replies spread over {np.median(arrive):.0f} ms); one blocking call per thread, 32 threads: "
                  f"median {np.median(threaded):.0f} ms, max {max(threaded):.0f} ms")
        finally:
            for w, _ in workers:
                w.stdin.close()
                try:
                    w.wait(30)
                except subprocess.TimeoutExpired:
                    w.kill()
                    w.wait()


def bench_load(tmp: str, n: int, per_worker: int = 16, rate_hz: float = 10.0, sessions: str = "client",
               runs: int = 1, gloves: str = "own") -> None:
    """A coordinator process with ``n`` clients in worker processes: CPU, memory, run start/stop, ``runs`` times.
    ``gloves``: the simulated gloves in processes of their own (one per client worker), or in the workers."""
    from acq_common import messages

    ep = endpoint()
    server = Proc(["server", "--listen", ep, "--data", os.path.join(tmp, f"load-server-{n}"), "--session", "load"],
                  os.path.join(tmp, f"load-server-{n}.log"))
    workers: list = []
    glove_procs: list = []
    data = os.path.join(tmp, f"load-clients-{n}")
    try:
        server.wait_log("coordinator ready", 30)
        ids = [f"c{i:03d}" for i in range(n)]
        for k in range(0, n, per_worker):
            ports = "-"
            if gloves == "own":
                ports = os.path.join(tmp, f"ports-{n}-{k}.json")
                glove_procs.append((_start_worker(["--glove-worker", ports, str(rate_hz), *ids[k:k + per_worker]]),
                                    ports))
                if not _wait_files([ports], 60):
                    print(f"the glove worker of clients {ids[k]}.. gave no ports within 60 s")
                    return
            ready = os.path.join(tmp, f"ready-{n}-{k}")
            workers.append((_start_worker(["--worker", ep, data, ready, str(rate_hz), sessions, ports,
                                           *ids[k:k + per_worker]]), ready))
        import zenoh

        with zenoh.open(_settings(connect=[ep]).client_config(wait=False)) as z:
            key = messages.Keys().coord_cmd
            if not _wait_idle(z, key, n):
                return
            held = 0
            for k in range(runs):
                held += _load_run(z, key, server.pid, workers, glove_procs or workers, data, ids, rate_hz,
                                  sessions, k + 1)
            if runs > 1:
                print(f"scheduled start held for {n} clients in {held} of {runs} runs")
    finally:
        for w, _ in workers + glove_procs:  # the clients first, while their ports are there
            try:
                w.stdin.close()
                w.wait(60)
            except subprocess.TimeoutExpired:
                w.kill()
                w.wait()
        server.close()


def _start_worker(args: list[str]) -> subprocess.Popen:
    return subprocess.Popen([sys.executable, "-m", "bench.bench_coordinator", *args], cwd=REPO,
                            stdin=subprocess.PIPE, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)


def _wait_files(paths: list[str], timeout: float) -> bool:
    deadline = time.monotonic() + timeout
    while not all(os.path.exists(p) for p in paths):
        if time.monotonic() >= deadline:
            return False
        time.sleep(0.05)
    return True


def _load_run(z, key: str, server_pid: int, workers: list, glove_procs: list, data: str, ids: list[str],
              rate_hz: float, sessions: str, number: int) -> bool:
    """One run of the load benchmark (idle, run start, the run, run stop), measured and reported;
    ``glove_procs``: the processes that simulate the gloves (the workers themselves, or their own)."""
    from acq_common import messages

    n = len(ids)
    worker_pids = [w.pid for w, _ in workers]
    own = [w.pid for w, _ in glove_procs if w.pid not in worker_pids]
    load_before = os.getloadavg()[0]
    meter = _CpuMeter(server_pid, worker_pids, own)
    meter.during("idle", lambda: time.sleep(3.0))
    t = time.perf_counter()
    start = meter.during("run start", lambda: messages.call(z, key, "run_start", timeout=120, at_s=0.5))
    t_start = time.perf_counter() - t
    ok = sum(1 for r in start["clients"].values() if r.get("ok"))
    meter.during("the run", lambda: time.sleep(3.0))
    t = time.perf_counter()
    try:
        stop = meter.during("run stop", lambda: messages.call(z, key, "run_stop", timeout=120, at_s=0.5))
    except messages.RemoteError as exc:  # the run failed to start, or ended: nothing to stop
        stop = {"clients": {}}
        print(f"  run stop: {exc}")
    t_stop = time.perf_counter() - t
    clean = sum(1 for r in stop["clients"].values() if r.get("closed") == "clean")
    print(f"run {number}: coordinator with {n} clients ({len(worker_pids)} worker processes, gloves at {rate_hz:g} Hz "
          f"{f'in {len(own)} processes of their own' if own else 'in the workers'}, "
          f"{'a Zenoh session per worker' if sessions == 'worker' else 'a Zenoh session per client'}), "
          f"load average before {load_before:.1f}, after {os.getloadavg()[0]:.1f}; "
          f"CPU in % of one core ({os.cpu_count()} cores on this machine, shared), RSS of the coordinator:")
    meter.report()
    print(f"  run start (prepare + start {ok}/{n} clients, --at +0.5s) {t_start * 1e3:.0f} ms; "
          f"run stop (0.5 s ahead, until {clean}/{n} closed clean) {t_stop * 1e3:.0f} ms")
    bad = [r["coverage"] for r in stop["clients"].values() if (r.get("coverage") or {}).get("verdict") == "incomplete"]
    if bad:  # the coordinator's own judgement of each recording (not part of "held")
        reasons = [reason for cov in bad for reason in cov.get("reasons", [])]  # the client's, then its streams'
        reasons += [reason for cov in bad for st in (cov.get("streams") or {}).values() for reason in st.get("reasons", [])]
        why = Counter(_kind(reason) for reason in reasons)
        example = {_kind(reason): reason for reason in reversed(reasons)}  # the first of each kind
        print(f"  {len(bad)} recording(s) judged incomplete: " + "; ".join(f"{k} {w} (e.g. {example[w]})"
                                                                          for w, k in why.most_common()))
    return _report_start(data, start, stop, ids, rate_hz, _truth(glove_procs, data, number))


def _truth(workers: list, data: str, number: int, timeout: float = 60.0) -> dict[str, np.ndarray]:
    """Each simulated glove's true record instants so far (``(n, 2)``: seq, wall ns), from the worker
    that simulates it (``handle simulate --truth``'s CSV, one file per glove)."""
    folders = [os.path.join(data, f"truth-{number}-{i}") for i in range(len(workers))]
    for (w, _), folder in zip(workers, folders):
        w.stdin.write(f"truth {folder}\n".encode())
        w.stdin.flush()
    from replay.cli import read_truth

    deadline = time.monotonic() + timeout
    out: dict[str, np.ndarray] = {}
    for folder in folders:
        if not _wait_files([os.path.join(folder, "done")], max(0.0, deadline - time.monotonic())):
            print(f"  no truth from a worker within {timeout:g} s ({folder})")
            continue
        for name in os.listdir(folder):
            if name.endswith(".csv"):
                out[name[:-4]] = read_truth(os.path.join(folder, name))
    return out


def _kind(reason: str) -> str:
    """A coverage reason without its numbers: ``early last sample``, ``N samples where ...``."""
    return re.sub(r"[-+]?\d[\d.]*%?", "N", reason.split(":")[0].split(" (")[0])


class _CpuMeter:
    """CPU of the coordinator, of the client workers and of the glove workers (if any) over named phases."""

    def __init__(self, server_pid: int, worker_pids: list[int], glove_pids: list[int]) -> None:
        import psutil

        self.server = psutil.Process(server_pid)
        self.workers = [psutil.Process(p) for p in worker_pids]
        self.gloves = [psutil.Process(p) for p in glove_pids]
        self.rows: list[tuple[str, float, float, float, float, float]] = []

    @staticmethod
    def _cpu(procs) -> float:
        return sum(sum(p.cpu_times()[:2]) for p in procs)

    def during(self, name: str, work):
        s0, w0, g0, t0 = self._cpu([self.server]), self._cpu(self.workers), self._cpu(self.gloves), time.perf_counter()
        out = work()
        dt = time.perf_counter() - t0
        self.rows.append((name, dt, (self._cpu([self.server]) - s0) / dt * 100,
                          (self._cpu(self.workers) - w0) / dt * 100, (self._cpu(self.gloves) - g0) / dt * 100,
                          self.server.memory_info().rss / 2**20))
        return out

    def report(self) -> None:
        for name, dt, server, workers, gloves, rss in self.rows:
            print(f"  {name:>9} ({dt:5.2f} s): coordinator {server:5.1f} %, RSS {rss:4.0f} MiB; "
                  f"client workers {workers:5.0f} %" + (f"; glove workers {gloves:4.0f} %" if self.gloves else ""))


def _wait_idle(z, key: str, n: int, timeout: float = 300.0) -> bool:
    from acq_common import messages

    deadline = time.monotonic() + timeout
    st: dict = {"clients": {}}
    while time.monotonic() < deadline:
        st = messages.call(z, key, "status", timeout=30)
        if sum(1 for c in st["clients"].values() if c["state"] == "idle" and (c.get("status") or {}).get("clock")) == n:
            return True
        time.sleep(0.5)
    print(f"only {len(st['clients'])} of {n} clients registered")
    return False


def _report_start(data: str, start: dict, stop: dict, ids: list[str], rate_hz: float,
                  truth: dict[str, np.ndarray]) -> bool:
    """When the start commands arrived, and the first sample of every file, against the scheduled start.

    The simulated gloves note the true instant of every record (``truth``), so each file's
    first sample is judged in truth: the start held when every client started, every start
    reply came before the instant, and every file begins with the first sample its glove took
    at or after the instant (none before it, none after it left out). The stamps are judged
    apart: the first sample's stamp against its true instant, and against the scheduled start
    on this machine's one clock and as the lab judges it (stamp + the client's measured offset
    to the coordinator), which a lab without the truth would go by.
    """
    from acq_common.errors import HandleError
    from importers import load

    at = start["at_ns"]
    period_ms = 1e3 / rate_hz
    replies = np.array([(r["reply_ns"] - at) / 1e6 for r in start["clients"].values() if r.get("reply_ns")])
    started = sum(1 for r in start["clients"].values() if r.get("ok"))
    late = int((replies > 0).sum())
    reasons = Counter(_reason(r.get("error", "")) for r in start["clients"].values() if not r.get("ok"))
    if reasons:
        print("  not started: " + "; ".join(f"{n} {why}" for why, n in reasons.most_common()))
    print(f"  start replies (coordinator clock) - scheduled start: min {replies.min():+.0f} ms, "
          f"max {replies.max():+.0f} ms; {late} of {len(replies)} arrived after the start instant")
    taken_late = [r["late_ns"] / 1e6 for r in start["clients"].values() if r.get("late_ns")]
    if taken_late:
        print(f"    {len(taken_late)} client(s) took the start after its instant (their own clocks), by up to "
              f"{max(taken_late):.0f} ms: their files begin at the instant all the same (held samples)")
    not_streaming = sum(1 for r in start["clients"].values() if r.get("streaming") is False)
    if not_streaming:
        print(f"    {not_streaming} client(s) prepared with a device not streaming yet")
    stamped, judged, errors, missing, verdicts, stamp_err = [], [], [], [], Counter(), []
    for cid in ids:
        path = os.path.join(data, cid, "load", f"run-{start['run']:03d}", f"{cid}.mcap")
        try:  # non-strict: a client still closing (or aborted) has no footer yet
            block = load(path, strict=False).streams["cyberglove/joints"]
            t0 = int(block.t_ns[0])
        except (OSError, IndexError, KeyError, HandleError) as exc:
            missing.append(f"{cid} ({type(exc).__name__})")
            continue
        clock = stop["clients"].get(cid, {}).get("clock") or {}
        stamped.append((t0 - at) / 1e6)
        judged.append((t0 + (clock.get("offset_ns") or 0) - at) / 1e6)
        errors.append((clock.get("error_ns") or 0) / 1e6)
        verdict, err = _first_in_truth(block.t_ns, block.seq, block.t_read_ns, truth.get(cid), at)
        verdicts[verdict] += 1
        if err is not None:
            stamp_err.append(err / 1e6)
    if missing:
        print(f"  {len(missing)} client(s) wrote no sample (not started, or aborted): {', '.join(missing[:6])}"
              + (" ..." if len(missing) > 6 else ""))
    if not stamped:
        print("  the scheduled start did not hold: no file has a sample")
        return False
    stamped, judged, errors = np.array(stamped), np.array(judged), np.array(errors)
    print(f"  first sample, stamped, - scheduled start over {len(stamped)} files (one clock): min {stamped.min():+.2f} ms, "
          f"median {np.median(stamped):+.2f} ms, max {stamped.max():+.2f} ms (one period at {rate_hz:g} Hz = "
          f"{period_ms:.0f} ms); as the lab judges it (stamp + the client's offset estimate): min {judged.min():+.2f} ms, "
          f"max {judged.max():+.2f} ms (offset error bounds up to {errors.max():.2f} ms); "
          f"{int((stamped >= period_ms + errors).sum())} over a period (+ that bound) after it")
    e = np.array(stamp_err)
    print("  first sample in truth: " + "; ".join(f"{n} {v}" for v, n in verdicts.most_common())
          + (f"; its stamp - its true instant: min {e.min():+.2f} ms, median {np.median(e):+.2f} ms, "
             f"max {e.max():+.2f} ms" if len(e) else ""))
    bad_first = sum(n for v, n in verdicts.items() if v != FIRST_HELD)
    why = [w for w, bad in ((f"{len(ids) - started} not started", started < len(ids)),
                            (f"{late} start replies after the instant", late > 0),
                            (f"{len(missing)} files without a sample", bool(missing)),
                            (f"{bad_first} files beginning elsewhere in truth", bad_first > 0)) if bad]
    print(f"  scheduled start {'did not hold' if why else 'held'} for {len(ids)} clients"
          + (f": {'; '.join(why)}" if why else ""))
    return not why


FIRST_HELD = "the glove's first sample at or after the instant"  # the verdict of a file that holds


def _first_in_truth(t_ns: np.ndarray, seq: np.ndarray, read_ns: np.ndarray, truth: np.ndarray | None,
                    at: int) -> tuple[str, int | None]:
    """Whether a file's first sample is, in truth, its glove's first at or after ``at``, and its
    stamp's error: ``truth`` (seq, true instant) of every record the glove sent. A file's
    samples are matched to the glove's records of the same stream (those within a second of
    the file's stamps) by their counter: the shift between the two counters is the one most
    of the file's samples agree on, each matched to the nearest true instant (the first ones,
    stamped by a young fit, may be far off; the fit settles within the run), made smaller
    while it would have a sample taken after it was read (stamps late by over half a period
    throughout are matched to the record after theirs)."""
    if truth is None or not len(truth):
        return "no truth", None
    near = truth[(truth[:, 1] > t_ns[0] - 1_000_000_000) & (truth[:, 1] < t_ns[-1] + 1_000_000_000)]
    if not len(near):
        return "no true record near the file's samples", None
    j = np.clip(np.searchsorted(near[:, 1], t_ns), 1, len(near) - 1)
    j -= (t_ns - near[j - 1, 1]) < (near[j, 1] - t_ns)  # the nearest true instant
    shifts, counts = np.unique(near[j, 0] - seq, return_counts=True)
    instants = dict(zip(near[:, 0].tolist(), near[:, 1].tolist()))
    shift = int(shifts[np.argmax(counts)])
    while any(instants.get(q + shift, -1) > r for q, r in zip(seq.tolist(), read_ns.tolist())):
        shift -= 1
    first = int(seq[0]) + shift
    if first not in instants:
        return "not matched to a record", None
    true_first, before = instants[first], instants.get(first - 1)
    err = int(t_ns[0]) - true_first
    if true_first < at:
        return "a sample from before the instant", err
    if before is not None and before >= at:
        return "a sample after the instant left out", err
    if before is None:
        return "the glove's stream began after the instant", err
    return FIRST_HELD, err


def _reason(error: str) -> str:
    """A client's failure without its names and numbers, so that alike failures count together."""
    return re.sub(r"\d+(\.\d+)?", "N", error.split(": ", 1)[-1])[:90] or "no error text"


def main(argv: list[str] | None = None) -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--pings", type=int, default=2000)
    ap.add_argument("--spread-clients", type=int, default=8)
    ap.add_argument("--spread-runs", type=int, default=3)
    ap.add_argument("--load-clients", type=int, nargs="*", default=[32, 128, 256],
                    help="client counts of the load benchmark (default 32 128 256)")
    ap.add_argument("--per-worker", type=int, default=16, help="clients per worker process (default 16)")
    ap.add_argument("--load-rate", type=float, default=10.0,
                    help="glove rate of the load benchmark's clients, Hz (default 10; it measures the fan-out)")
    ap.add_argument("--load-sessions", choices=("client", "worker"), default="client",
                    help="the load benchmark's Zenoh sessions: one per client (default), or one per worker "
                         "process shared by its clients (each keeps its own token, keys and publishers)")
    ap.add_argument("--load-gloves", choices=("own", "worker"), default="own",
                    help="where the load benchmark's simulated gloves run: in processes of their own, one per "
                         "client worker (default; a device's timing does not depend on its client), or in the "
                         "client workers (their threads then wait for the workers' interpreter lock)")
    ap.add_argument("--load-runs", type=int, default=1,
                    help="runs of the load benchmark per client count, one after the other (default 1)")
    ap.add_argument("--fanout", type=int, nargs="*", default=[32, 128, 256],
                    help="responder counts of the fan-out benchmark (default 32 128 256)")
    ap.add_argument("--secure", action="store_true",
                    help="round trip with password logins and roles (the coordinator as its own session)")
    ap.add_argument("--worker", nargs="+", help=argparse.SUPPRESS)
    ap.add_argument("--stub-worker", nargs="+", help=argparse.SUPPRESS)
    ap.add_argument("--glove-worker", nargs="+", help=argparse.SUPPRESS)
    args = ap.parse_args(argv)
    if args.worker:
        ep, data, ready, rate, sessions, ports, *ids = args.worker
        worker(ep, data, ids, ready, float(rate), sessions == "worker", ports)
        return
    if args.glove_worker:
        ports, rate, *ids = args.glove_worker
        glove_worker(ports, float(rate), ids)
        return
    if args.stub_worker:
        ep, ready, *ids = args.stub_worker
        stub_worker(ep, ready, ids)
        return
    with tempfile.TemporaryDirectory(prefix="bench-coord-") as tmp:
        if args.pings:
            bench_round_trip(tmp, args.pings, args.secure)
        if args.spread_clients:
            bench_spread(tmp, args.spread_clients, args.spread_runs)
        for n in args.fanout:
            bench_fanout(tmp, n)
        for n in args.load_clients:
            bench_load(tmp, n, args.per_worker, args.load_rate, args.load_sessions, args.load_runs, args.load_gloves)


if __name__ == "__main__":
    main()
