"""What a client and the coordinator cost when a lab has hundreds of clients: writes per
second of a slow device, clock probes at a prepare, the coordinator's priority, and its
clients' statuses flooding in while it is busy.

Real parts throughout: a coordinator (router on loopback), a glove simulator on a
pseudo-terminal and its driver, a ``handle server`` process.
"""

from __future__ import annotations

import dataclasses
import os
import subprocess
import sys
import threading
import time

import numpy as np
import pytest

import acq_clients.client as client_mod
import acq_clients.clock_keeping as clock_keeping
from acq_clients.devices import driver_class
from acq_clients.recorder import RunRecorder
from acq_clients.writing import RUN_WAIT_S
from acq_common import messages
from acq_common.priority import READ_NICE
from acq_common.zenoh_config import ZenohSettings
from acq_server.commands import _start_line
from importers import load
from replay.simulators import open_simulator
from tests.support.zenoh_router import endpoint, procs, router_endpoint, wait_until  # noqa: F401  (fixtures)
from tests.test_client import _wait_run_closed, coord, start_client  # noqa: F401  (fixtures)

STREAM = "cyberglove/joints"


def test_a_slow_device_is_written_in_batches_and_nothing_is_lost(coord, start_client, tmp_path, monkeypatch):
    """At 10 Hz the writer used to wake and write once per frame (20 wake-ups a second with
    its gathering wait); now it writes what has gathered every RUN_WAIT_S."""
    writes = []
    real = RunRecorder.write_blocks

    def counting(self, blocks):
        n = sum(len(b) for b in blocks)
        if n and self.start_client_ns is not None:
            writes.append(n)
        return real(self, blocks)
    monkeypatch.setattr(RunRecorder, "write_blocks", counting)
    client = start_client("glove", rate=10.0)
    assert coord.wait_for_clients(["glove"], 10)
    coord.run_start(at_s=0.3)
    wait_until(lambda: client.received.get(STREAM, 0) >= 40, 20, "4 s of samples at 10 Hz")
    coord.run_stop(at_s=0.2)
    last = _wait_run_closed(coord, "glove", 1, 15)
    assert last["closed"] == "clean"
    frames = sum(writes)
    assert frames >= 30, writes
    # one write per frame before; at most one per RUN_WAIT_S (plus the start's and stop's) now
    assert len(writes) * 2 <= frames, f"{len(writes)} writes for {frames} frames: {writes}"
    assert max(writes) <= 10.0 * 2 * RUN_WAIT_S + 8, writes  # nothing kept back for long
    for ext in ("xml", "mcap"):
        rec = load(tmp_path / "glove" / coord.session.name / "run-001" / f"glove.{ext}")
        seq = rec.streams[STREAM].seq
        assert len(seq) == last["counts"][STREAM]["count"] and np.all(np.diff(seq) == 1), ext  # none lost


def test_a_prepare_with_a_fresh_estimate_sends_no_probes(coord, start_client, tmp_path, monkeypatch):
    """With an estimate taken within the probe period, the prepare's offset record is that estimate:
    a burst from every client at once, while hundreds of devices start, would be the loosest."""
    bursts = []
    real = clock_keeping.probe_burst

    def counting(*args, **kw):
        bursts.append(threading.current_thread().name)
        return real(*args, **kw)
    monkeypatch.setattr(clock_keeping, "probe_burst", counting)
    client = start_client("glove", rate=50.0, probe_period_s=60.0)
    assert coord.wait_for_clients(["glove"], 10)
    wait_until(lambda: client.estimate is not None, 10, "the first offset estimate")
    est, before = client.estimate, len(bursts)
    coord.call("glove", "prepare", session="s1", run=1, name="")
    wait_until(lambda: client.recorder is not None and client.recorder.summary.files, 5, "prepared")
    coord.call("glove", "abort", session="s1", run=1)
    _wait_run_closed(coord, "glove", 1, 15)
    rec = load(tmp_path / "glove" / "s1" / "run-001" / "glove.mcap", strict=False)
    prepared = [c for c in rec.clock if c.kind == "offset" and c.phase == "prepare"]
    assert [(c.offset_ns, c.t_ns) for c in prepared] == [(est.offset_ns, est.t_ns)]
    assert len(bursts) == before, "the prepare probed although its estimate was fresh"

    # An estimate older than the probe period: the prepare probes.
    client.estimate = dataclasses.replace(client.estimate, t_ns=client.estimate.t_ns - int(120e9))
    coord.call("glove", "prepare", session="s1", run=2, name="")
    wait_until(lambda: len(bursts) > before, 10, "a probe burst at the prepare")
    coord.call("glove", "abort", session="s1", run=2)
    _wait_run_closed(coord, "glove", 2, 15)


def _nice_by_thread(pid: int) -> dict[str, set[int]]:
    """Thread name -> the nice values of the threads of that name."""
    out: dict[str, set[int]] = {}
    for tid in os.listdir(f"/proc/{pid}/task"):
        with open(f"/proc/{pid}/task/{tid}/stat") as f:
            name, rest = f.read().split(" (", 1)[1].rsplit(")", 1)
        out.setdefault(name, set()).add(int(rest.split()[16]))  # field 19: nice
    return out


def _nice_of_threads(pid: int) -> set[int]:
    return set().union(*_nice_by_thread(pid).values())


def _may_raise_priority() -> bool:
    code = "import os; os.setpriority(os.PRIO_PROCESS, 0, -10)"
    return subprocess.run([sys.executable, "-c", code], capture_output=True).returncode == 0


def test_the_coordinator_runs_at_raised_priority_unless_told(procs, tmp_path, router_endpoint):
    server = procs(["server", "--listen", router_endpoint, "--data", str(tmp_path / "a"), "--session", "p"],
                   str(tmp_path / "a.log"))
    server.wait_log("coordinator ready", 30)
    if _may_raise_priority():
        assert _nice_of_threads(server.pid) == {-10}, server.log()  # every thread, Zenoh's too
        assert "coordinator: running at nice -10" in server.log()
    else:
        assert "could not raise its priority to nice -10" in server.log(), server.log()
    normal = procs(["server", "--listen", endpoint(), "--data", str(tmp_path / "b"), "--session", "q",
                    "--normal-priority"], str(tmp_path / "b.log"))
    normal.wait_log("coordinator ready", 30)
    assert _nice_of_threads(normal.pid) == {os.getpriority(os.PRIO_PROCESS, 0)}


def test_a_client_process_runs_its_network_threads_at_the_reading_priority(procs, tmp_path, router_endpoint):
    """Zenoh's threads carry a client's command replies and clock probes: on a busy machine a start
    handled in a millisecond waited there for hundreds. They start at the reading priority; the
    client's other threads (writer, status) stay at normal priority."""
    if not _may_raise_priority():
        pytest.skip("this user may not lower nice values (CAP_SYS_NICE)")
    server = procs(["server", "--listen", router_endpoint, "--data", str(tmp_path / "srv"), "--session", "p",
                    "--normal-priority"], str(tmp_path / "srv.log"))
    server.wait_log("coordinator ready", 30)
    with open_simulator("cyberglove", rate_hz=50).start() as sim:
        client = procs(["client", "cyberglove", "--id", "c1", "--connect", router_endpoint, "--data",
                        str(tmp_path / "c1"), "--port", sim.driver_config["port"]], str(tmp_path / "c1.log"))
        client.wait_log("connected, device", 30)
        nice = _nice_by_thread(client.pid)
    network = {n: v for n, v in nice.items() if n.split("-")[0] in ("rx", "tx", "net", "app")}
    assert network and all(v == {READ_NICE} for v in network.values()), nice
    assert 0 in nice.get("python", set()) | nice.get("handle", set()), nice  # the process itself is not raised


def test_the_registry_answers_is_alive_without_listing_everyone(coord, start_client):
    start_client("glove", rate=50.0)
    assert coord.wait_for_clients(["glove"], 10)
    assert coord.registry.is_alive("glove") and not coord.registry.is_alive("nobody")


def test_a_flood_of_statuses_while_the_registry_is_busy_does_not_hold_back_replies(coord, router_endpoint):
    """Hundreds of clients send a status each a second. When the coordinator's status thread fell
    behind, a callback queue of 256 filled and Zenoh stopped reading the link the statuses came on,
    and with it the replies to the coordinator's commands: the statuses now go to a ring."""
    import zenoh

    keys, cid = coord.keys, "busy"
    conf = ZenohSettings(connect=[router_endpoint]).client_config()
    with zenoh.open(conf) as z:
        token = z.liveliness().declare_token(keys.client(cid))
        answering = z.declare_queryable(keys.client_cmd(cid), lambda q: messages.serve(q, lambda m: messages.ok(), messages.CLIENT_OPS))
        status = z.declare_publisher(keys.client_status(cid), congestion_control=zenoh.CongestionControl.DROP)
        status.put(messages.encode({"id": cid, "state": messages.IDLE, "n": "first"}))
        assert coord.wait_for_clients([cid], 10)
        with coord._doc_lock:  # the status thread waits here, as it does behind a save of session.json
            for n in range(2000):  # far more than the 256 of a callback's queue
                status.put(messages.encode({"id": cid, "state": messages.IDLE, "n": n}))
            t0 = time.monotonic()
            assert coord.call(cid, "ping")["ok"]  # its reply comes on the same link, after the statuses
            replied_s = time.monotonic() - t0
        status.put(messages.encode({"id": cid, "state": messages.IDLE, "n": "last"}))
        wait_until(lambda: (coord.registry.get(cid).status or {}).get("n") == "last", 10, "the newest status taken")
        assert replied_s < coord.timeout, replied_s
        for e in (status, answering, token):
            e.undeclare()


def test_a_start_taken_after_its_instant_still_cuts_there_and_says_how_late(coord, start_client, tmp_path):
    """Under load a start can reach a client after its instant: the client cuts at the instant
    from the samples it held, and its reply (printed by ``handle run start``) says how late."""
    client = start_client("glove", rate=50.0)
    assert coord.wait_for_clients(["glove"], 10)
    prepared = coord.call("glove", "prepare", session="s1", run=1, name="")
    assert prepared["streaming"] is True
    wait_until(lambda: client.received.get(STREAM, 0) >= 25, 10, "half a second held")
    at_ns = coord.clock() - 300_000_000  # the instant passed 0.3 s ago
    reply = coord.call("glove", "start", session="s1", run=1, at_ns=at_ns)
    assert reply["late_ns"] >= 300_000_000, reply
    assert "the start reached it 0.3" in _start_line(reply) and "files begin at the instant" in _start_line(reply)
    coord.call("glove", "stop", session="s1", run=1, at_ns=coord.clock() + 200_000_000)
    last = _wait_run_closed(coord, "glove", 1, 15)
    assert last["closed"] == "clean"
    rec = load(tmp_path / "glove" / "s1" / "run-001" / "glove.mcap").streams[STREAM]
    first = int(rec.t_ns[0]) - reply["client_ns"]
    assert 0 <= first < 20_000_000 + 5_000_000, first / 1e6  # the first sample of its period, not the reply's
    assert np.all(np.diff(rec.seq) == 1)


def test_a_device_not_streaming_at_its_prepare_is_reported_at_the_start(coord, start_client, monkeypatch):
    """A prepare answers once the device streams, 3.5 s at most: a device slower than that is
    named in the run start's result, since its first samples may come after the start."""
    gate = threading.Event()
    base = driver_class("cyberglove")

    class SlowToStart(base):  # a glove that takes its time to begin streaming
        def start(self):
            gate.wait(10)
            return super().start()

    monkeypatch.setattr(client_mod, "PREPARE_STREAM_WAIT_S", 0.3)
    start_client("glove", rate=50.0, driver=SlowToStart)
    assert coord.wait_for_clients(["glove"], 10)
    try:
        res = coord.run_start(at_s=0.3)
    finally:
        gate.set()
    entry = res["clients"]["glove"]
    assert entry["ok"] and entry["streaming"] is False, entry
    assert "WARNING its device was not streaming yet" in _start_line(entry)
    assert coord.session.current_run()["clients"]["glove"]["streaming"] is False  # in the run's record too
    coord.run_stop(at_s=0.2)


def _while_the_clients_lock_is_held(client, call):
    """``call()`` while another thread holds the client's lock, as a writer preempted inside its
    write would (released once ``call`` returns, or after 10 s)."""
    held, answered = threading.Event(), threading.Event()

    def hold():
        with client._lock:
            held.set()
            answered.wait(10)

    holder = threading.Thread(target=hold)
    holder.start()
    try:
        assert held.wait(5)
        return call()
    finally:
        answered.set()
        holder.join(10)


def test_a_start_does_not_wait_for_a_thread_that_holds_the_clients_lock(coord, start_client, tmp_path):
    """The writer, status and clock threads take the client's lock at an ordinary priority; on a
    saturated machine one of them can hold it, unscheduled, for a large part of a second. A
    start (on the scheduled start's critical path, at the reading priority) takes only the lock
    of the scheduled instants, so it is answered while another thread holds the big one."""
    client = start_client("glove", rate=50.0)
    assert coord.wait_for_clients(["glove"], 10)
    coord.call("glove", "prepare", session="s1", run=1, name="")
    reply = _while_the_clients_lock_is_held(
        client, lambda: coord.call("glove", "start", session="s1", run=1, at_ns=coord.clock() + 500_000_000))
    assert reply["client_ns"] and "late_ns" not in reply
    coord.call("glove", "stop", session="s1", run=1, at_ns=coord.clock() + 800_000_000)
    last = _wait_run_closed(coord, "glove", 1, 15)
    assert last["closed"] == "clean"
    rec = load(tmp_path / "glove" / "s1" / "run-001" / "glove.mcap").streams[STREAM]
    assert 0 <= int(rec.t_ns[0]) - reply["client_ns"] < 20_000_000 + 5_000_000  # cut at the instant


def test_a_stop_does_not_wait_for_a_thread_that_holds_the_clients_lock(coord, start_client, tmp_path):
    """The same for a stop: behind the client's lock, stops reached hundreds of clients up to 2.7 s
    after their instant on a saturated machine, by when the samples after it were in the files."""
    client = start_client("glove", rate=50.0)
    assert coord.wait_for_clients(["glove"], 10)
    coord.call("glove", "prepare", session="s1", run=1, name="")
    coord.call("glove", "start", session="s1", run=1, at_ns=coord.clock() + 200_000_000)
    reply = _while_the_clients_lock_is_held(
        client, lambda: coord.call("glove", "stop", session="s1", run=1, at_ns=coord.clock() + 500_000_000))
    assert reply["client_ns"] and "late_ns" not in reply
    last = _wait_run_closed(coord, "glove", 1, 15)
    assert last["closed"] == "clean" and "stop_late_ns" not in last
    rec = load(tmp_path / "glove" / "s1" / "run-001" / "glove.mcap").streams[STREAM]
    assert 0 < reply["client_ns"] - int(rec.t_ns[-1]) <= 20_000_000 + 5_000_000  # cut at the instant


def test_a_client_declares_its_live_publishers_once_its_device_is_open(coord, start_client):
    """Before any run: declared at a stream's first sample, hundreds of clients declared theirs
    with the first run's start, on the network and in the router that carries the start."""
    client = start_client("glove", rate=50.0, live_hz=10.0)
    assert coord.wait_for_clients(["glove"], 10)
    wait_until(lambda: set(client._live_pubs) == set(client.dev.streams), 10, "live publishers declared")
    assert client.recorder is None and not client._want_streaming.is_set()  # no run, no stream yet
