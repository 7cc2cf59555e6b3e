"""The acquisition client runtime against a real coordinator (router on loopback),
with a real driver reading a simulated CyberGlove on a pseudo-terminal."""

from __future__ import annotations

import hashlib
import json
import os
import threading

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from acq_clients.client import AcqClient
from acq_clients.client_options import ClientOptions
from acq_clients.clocksync import skewed_clock
from acq_clients.devices import driver_class
from acq_clients.devices.base import DeviceState
from acq_common import messages
from acq_common.zenoh_config import ZenohSettings
from acq_server.coordinator import Coordinator
from importers import load
from replay.simulators import open_simulator
from tests.support.zenoh_router import assert_cut, router_endpoint, wait_until  # noqa: F401  (fixture)

RATE = 100.0
PERIOD_NS = int(1e9 / RATE)
STREAM = "cyberglove/joints"


@pytest.fixture
def coord(tmp_path, router_endpoint):
    with Coordinator(str(tmp_path / "server"), ZenohSettings(listen=[router_endpoint]), session="s1") as c:
        yield c


@pytest.fixture
def start_client(tmp_path, router_endpoint):
    """Start in-process clients (glove simulator on a pty each); all stopped at teardown."""
    running = []

    def start(cid="glove", clock=None, driver=None, rate=None, **opts):
        sim = open_simulator("cyberglove", rate_hz=rate or RATE).start()
        kw = {"clock": clock} if clock else {}
        dev = (driver or driver_class("cyberglove"))(**sim.driver_config, **kw, **({"rate_hz": rate} if rate else {}))
        opts.setdefault("probe_period_s", 1.0)
        options = ClientOptions(cid, str(tmp_path / cid), ZenohSettings(connect=[router_endpoint]),
                                **({"clock": clock} if clock else {}), **opts)
        client = AcqClient(dev, options)
        stop = threading.Event()
        t = threading.Thread(target=client.serve, args=(stop,), name=f"serve-{cid}")
        t.start()
        running.append((stop, t, sim))
        return client

    yield start
    for stop, t, sim in running:
        stop.set()
        t.join(timeout=15)
        sim.stop()
        assert not t.is_alive(), "client did not shut down"


def _wait_run_closed(coord, cid, run, timeout=10.0):
    def closed(clients):
        st = clients[cid].status or {}
        return (st.get("last_run") or {}).get("run") == run and st.get("run") is None
    assert coord.registry.wait(closed, timeout), f"{cid} did not close run {run}"
    return coord.registry.get(cid).status["last_run"]


def test_client_registers_and_answers_commands(coord, start_client):
    start_client("glove")
    assert coord.wait_for_clients(["glove"], 10)
    assert coord.registry.wait(lambda c: c["glove"].status.get("device_state") == "open", 10)
    st = coord.registry.get("glove").status
    assert st["device"] == "cyberglove" and st["state"] == messages.IDLE and STREAM in st["streams"]
    reply = coord.call("glove", "ping")
    assert reply["id"] == "glove" and abs(reply["t_ns"] - coord.clock()) < 1e9
    assert coord.call("glove", "state")["status"]["id"] == "glove"


def test_scheduled_cut_both_files_and_clock_records(coord, start_client, tmp_path):
    client = start_client("glove")
    assert coord.wait_for_clients(["glove"], 10)
    res = coord.call("glove", "prepare", session="s1", run=1, name="cut")
    assert res["files"] == ["run-001/glove.xml", "run-001/glove.mcap"]
    wait_until(lambda: client.received.get(STREAM, 0) > 20, 10, "samples before the start")
    start = coord.clock() + int(0.4e9)
    coord.call("glove", "start", session="s1", run=1, at_ns=start)
    wait_until(lambda: client.state() == messages.RECORDING, 5, "recording state")
    stop = coord.clock() + int(0.8e9)
    coord.call("glove", "stop", session="s1", run=1, at_ns=stop)
    last = _wait_run_closed(coord, "glove", 1)
    assert last["closed"] == "clean" and last["start_ns"] == start and last["stop_ns"] == stop
    folder = tmp_path / "glove" / "s1" / "run-001"
    recs = [load(folder / "glove.xml"), load(folder / "glove.mcap")]
    for rec in recs:
        t = rec.streams[STREAM].t_ns
        assert rec.footer.closed == "clean"
        assert_cut(t, start, stop, PERIOD_NS, seq=rec.streams[STREAM].seq, what=rec.path)
        assert np.all(np.diff(t) > 0)
        phases = {(c.kind, c.phase) for c in rec.clock}
        assert {("offset", "prepare"), ("ntp", "prepare"), ("offset", "stop")} <= phases
        assert rec.header.session_id == "s1" and rec.header.run_id == "run-001" and rec.header.client_id == "glove"
    np.testing.assert_array_equal(recs[0].streams[STREAM].t_ns, recs[1].streams[STREAM].t_ns)
    np.testing.assert_array_equal(recs[0].streams[STREAM].values, recs[1].streams[STREAM].values)
    assert last["counts"][STREAM]["count"] == len(recs[0].streams[STREAM].t_ns)


def test_skewed_client_clock_cuts_on_coordinator_time(coord, start_client, tmp_path):
    offset = 250_000_000  # this client's clock runs 250 ms ahead of the coordinator
    client = start_client("fast", clock=skewed_clock(offset))
    assert coord.wait_for_clients(["fast"], 10)
    assert coord.registry.wait(lambda c: (c["fast"].status or {}).get("clock") is not None, 10)
    est = coord.registry.get("fast").status["clock"]
    # the true offset (coordinator minus client) lies within the estimate's error bound
    assert abs(est["offset_ns"] + offset) <= est["error_ns"]
    coord.call("fast", "prepare", session="s1", run=1)
    start = coord.clock() + int(0.4e9)
    stop = start + int(0.6e9)
    coord.call("fast", "start", session="s1", run=1, at_ns=start)
    coord.call("fast", "stop", session="s1", run=1, at_ns=stop)
    _wait_run_closed(coord, "fast", 1)
    rec = load(tmp_path / "fast" / "s1" / "run-001" / "fast.mcap")
    offsets = [c for c in rec.clock if c.kind == "offset"]
    assert all(abs(c.offset_ns + offset) <= c.error_ns for c in offsets)
    err = max(c.error_ns for c in offsets)  # the cut is as good as the estimate
    t = rec.streams[STREAM].t_ns - offset  # back on the coordinator clock
    assert_cut(t, start, stop, PERIOD_NS, seq=rec.streams[STREAM].seq, tol_ns=2 * err, what="fast")
    assert client.estimate is not None and abs(client.estimate.offset_ns + offset) <= client.estimate.error_ns


def test_live_data_and_status_publications(coord, start_client):
    client = start_client("glove")
    assert coord.wait_for_clients(["glove"], 10)
    sub = coord.subscribe_live("glove", size=4)
    try:
        coord.call("glove", "prepare", session="s1", run=1)
        sample = sub.recv()  # blocks until the first live sample
        assert str(sample.key_expr) == f"handle/clients/glove/live/{STREAM}"
        msg = json.loads(sample.payload.to_bytes())
        assert len(msg["values"]) == 22 and msg["t_ns"] > 0
        assert coord.registry.wait(lambda c: c["glove"].status["state"] == messages.PREPARED, 5)
        assert coord.registry.wait(lambda c: c["glove"].status["rates"].get(STREAM, 0) > RATE / 2, 5)
        # live data is decimated: about 30 samples a second out of 100
        seqs = [json.loads(sub.recv().payload.to_bytes())["seq"] for _ in range(10)]
        assert all(b - a >= 2 for a, b in zip(seqs, seqs[1:])), seqs
        coord.call("glove", "abort")
        assert coord.registry.wait(lambda c: (c["glove"].status.get("last_run") or {}).get("closed") == "aborted", 5)
    finally:
        sub.undeclare()
    assert client.state() == messages.IDLE


@pytest.mark.parametrize(
    "fields, match",
    [
        ({"session": "../../etc", "run": 1}, "path separator"),
        ({"session": "/abs", "run": 1}, "path separator"),
        ({"session": "..", "run": 1}, "'..'"),
        ({"session": "s1", "run": -1}, "out of range"),
        ({"session": "s1", "run": "1; rm"}, "must be an integer"),
        ({"session": "s1", "run": 1, "name": "a/b"}, "path separator"),
        ({"session": "x" * 200, "run": 1}, "at most 64"),
    ],
)
def test_unsafe_prepare_rejected_and_nothing_created(coord, start_client, tmp_path, fields, match):
    start_client("glove")
    assert coord.wait_for_clients(["glove"], 10)
    before = sorted(p for p in (tmp_path).rglob("*") if "server" not in p.parts)
    with pytest.raises(messages.RemoteError, match=match):
        coord.call("glove", "prepare", **fields)
    after = sorted(p for p in (tmp_path).rglob("*") if "server" not in p.parts)
    assert before == after
    assert coord.call("glove", "state")["status"]["state"] == messages.IDLE


def test_busy_idempotent_and_never_overwrites(coord, start_client):
    start_client("glove")
    assert coord.wait_for_clients(["glove"], 10)
    coord.call("glove", "prepare", session="s1", run=1)
    assert coord.call("glove", "prepare", session="s1", run=1)["already"] is True
    with pytest.raises(messages.RemoteError, match="busy with s1 run 1"):
        coord.call("glove", "prepare", session="s1", run=2)
    with pytest.raises(messages.RemoteError, match="run 7 is not prepared"):
        coord.call("glove", "start", session="s1", run=7, at_ns=1)
    now = coord.clock()
    coord.call("glove", "start", session="s1", run=1, at_ns=now)
    coord.call("glove", "stop", session="s1", run=1, at_ns=now + int(0.2e9))
    _wait_run_closed(coord, "glove", 1)
    assert coord.call("glove", "stop", session="s1", run=1, at_ns=now)["already"] is True
    with pytest.raises(messages.RemoteError, match="already exist.*never overwritten"):
        coord.call("glove", "prepare", session="s1", run=1)


def test_prepare_answers_once_the_device_streams_and_the_close_stops_it(coord, start_client):
    """A prepare's reply means the device streams (the coordinator schedules the start after it);
    between runs the device is stopped, and the threads that wait long are woken for both."""
    client = start_client("glove")
    assert coord.wait_for_clients(["glove"], 10)
    wait_until(lambda: client.dev.state == DeviceState.OPEN, 10, "the glove opened")
    coord.call("glove", "prepare", session="s1", run=1)
    assert client.dev.state == DeviceState.STREAMING
    now = coord.clock()
    coord.call("glove", "start", session="s1", run=1, at_ns=now)
    coord.call("glove", "stop", session="s1", run=1, at_ns=now + int(0.2e9))
    _wait_run_closed(coord, "glove", 1)
    wait_until(lambda: client.dev.state == DeviceState.OPEN, 2, "the glove stopped after the run")
    coord.call("glove", "prepare", session="s1", run=2)
    assert client.dev.state == DeviceState.STREAMING


class HeldGlove(driver_class("cyberglove")):
    """The glove's driver, whose reads wait while ``free`` is clear: a reading thread the host
    does not run (a busy machine), while the glove goes on streaming into the port."""

    def __init__(self, **kw) -> None:
        super().__init__(**kw)
        self.free = threading.Event()
        self.free.set()

    def read(self, timeout: float = 0.1):
        self.free.wait()
        return super().read(timeout)


def test_a_reader_held_back_at_the_stop_still_records_up_to_the_stop(coord, start_client, tmp_path):
    # The stop is an instant of the samples' time: a reader held back across it finds the run's
    # last samples waiting in the port. Closing at the stop's host time (plus the grace) lost them.
    client = start_client("glove", driver=HeldGlove)
    assert coord.wait_for_clients(["glove"], 10)
    coord.call("glove", "prepare", session="s1", run=1)
    wait_until(lambda: client.received.get(STREAM, 0) > 20, 10, "samples before the start")
    start = coord.clock() + int(0.4e9)
    coord.call("glove", "start", session="s1", run=1, at_ns=start)
    wait_until(lambda: client.state() == messages.RECORDING, 5, "recording state")
    n = client.received.get(STREAM, 0)  # past the device clock's warm-up (it holds the first second)
    wait_until(lambda: client.received.get(STREAM, 0) >= n + 50 and not client.dev.holding(), 10, "samples written")
    stop = coord.clock() + int(0.6e9)
    coord.call("glove", "stop", session="s1", run=1, at_ns=stop)
    wait_until(lambda: coord.clock() >= stop - int(0.3e9), 5, "0.3 s before the stop")
    client.dev.free.clear()
    # held until well past the stop and its grace: the writer has had its chance to close
    wait_until(lambda: coord.clock() >= stop + int(3 * client.opt.stop_grace_s * 1e9), 5, "past the stop")
    client.dev.free.set()
    last = _wait_run_closed(coord, "glove", 1)
    assert last["closed"] == "clean"
    rec = load(tmp_path / "glove" / "s1" / "run-001" / "glove.mcap")
    s = rec.streams[STREAM]
    assert_cut(s.t_ns, start, stop, PERIOD_NS, seq=s.seq, what="held reader")
    assert np.all(np.diff(s.seq) == 1) and rec.footer.dropped == 0


def test_file_service_lists_reads_and_refuses_traversal(coord, start_client, tmp_path):
    start_client("glove")
    assert coord.wait_for_clients(["glove"], 10)
    now = coord.clock()
    coord.call("glove", "prepare", session="s1", run=1)
    key = coord.keys.client_files("glove")
    listing = messages.call(coord.z, key, "list", session="s1")["files"]
    assert [f["complete"] for f in listing] == [False, False]  # still recording: not offered as finished
    coord.call("glove", "start", session="s1", run=1, at_ns=now)
    coord.call("glove", "stop", session="s1", run=1, at_ns=now + int(0.3e9))
    _wait_run_closed(coord, "glove", 1)
    listing = {f["path"]: f for f in messages.call(coord.z, key, "list", session="s1")["files"]}
    path = tmp_path / "glove" / "s1" / "run-001" / "glove.mcap"
    data = path.read_bytes()
    assert listing["run-001/glove.mcap"]["sha256"] == hashlib.sha256(data).hexdigest()
    chunk, info = messages.call(coord.z, key, "read", raw=True, session="s1", path="run-001/glove.mcap", offset=10, size=100)
    assert chunk == data[10:110] and info["size"] == len(data)
    (tmp_path / "glove" / "s1" / "run-001" / "other.xml").write_text("not yours")
    for bad, match in [("../../../etc/passwd", "not of the form"), ("/etc/passwd", "absolute"),
                       ("run-001/../../x.xml", "not of the form"), ("run-001/other.xml", "not a file of client glove")]:
        with pytest.raises(messages.RemoteError, match=match):
            messages.call(coord.z, key, "read", raw=True, session="s1", path=bad)
    with pytest.raises(messages.RemoteError, match="path separator"):
        messages.call(coord.z, key, "list", session="../glove")
    with pytest.raises(messages.RemoteError, match="out of range"):
        messages.call(coord.z, key, "read", raw=True, session="s1", path="run-001/glove.xml", size=messages.MAX_CHUNK_BYTES + 1)


def test_bad_status_publications_ignored_and_counted(coord, router_endpoint):
    import zenoh

    good = {"v": 1, "id": "evil", "state": "recording", "device": "cyberglove",
            "run": {"session": "s1", "run": 1}}
    bad = [
        ("handle/clients/evil/status", b"{not json"),
        ("handle/clients/evil/status", json.dumps({**good, "id": "other"}).encode()),
        ("handle/clients/evil/status", json.dumps({**good, "state": "exploded"}).encode()),
        ("handle/clients/evil/status", json.dumps({**good, "run": {"session": "../../etc", "run": 1}}).encode()),
        ("handle/clients/evil/status", json.dumps({**good, "run": {"session": "s1", "run": "1"}}).encode()),
        ("handle/clients/evil/status", json.dumps({**good, "v": 2}).encode()),
        ("handle/clients/evil/status", b" " * (messages.MAX_MESSAGE_BYTES + 10)),
        ("handle/clients/a b/status", json.dumps({**good, "id": "a b"}).encode()),
    ]
    manifest = (coord.session.path, open(coord.session.path).read())
    with zenoh.open(ZenohSettings(connect=[router_endpoint]).client_config(wait=False)) as z:
        for key, payload in bad:
            z.put(key, payload, congestion_control=zenoh.CongestionControl.BLOCK)
        z.put("handle/clients/probe/status", json.dumps({**good, "id": "probe", "state": "idle", "run": None}).encode(),
              congestion_control=zenoh.CongestionControl.BLOCK)
        # publications from one session arrive in order: once the good one is in, all bad ones were seen
        assert coord.registry.wait(lambda c: "probe" in c, 5)
    assert coord.registry.rejected == len(bad)
    assert coord.registry.get("evil") is None or coord.registry.get("evil").status is None
    assert open(manifest[0]).read().count("evil") == 0
    assert not coord.session.has_run(1)


def test_can_device_client_cuts_every_stream(coord, tmp_path, router_endpoint):
    """The runtime is device-agnostic: the Rubik cube on a python-can virtual bus, two streams."""
    with open_simulator("rubik", rate_hz=100) as sim:
        dev = driver_class("rubik")(**sim.driver_config)
        client = AcqClient(dev, ClientOptions("cube", str(tmp_path / "cube"), ZenohSettings(connect=[router_endpoint])))
        stop_ev = threading.Event()
        t = threading.Thread(target=client.serve, args=(stop_ev,))
        t.start()
        try:
            assert coord.wait_for_clients(["cube"], 10)
            res = coord.run_start(at_s=0.3)
            assert res["clients"]["cube"]["ok"], res
            stop = coord.run_stop(at_s=0.8)
            entry = stop["clients"]["cube"]
            assert entry["closed"] == "clean"
        finally:
            stop_ev.set()
            t.join(15)
    rec = load(tmp_path / "cube" / "s1" / "run-001" / "cube.xml")
    start_ns, stop_ns = res["at_ns"], stop["at_ns"]
    for name in ("rubik/taxels", "rubik/accel"):
        tt = rec.streams[name].t_ns
        assert len(tt) > 30
        assert_cut(tt, start_ns, stop_ns, PERIOD_NS, seq=rec.streams[name].seq, what=name)
        assert entry["counts"][name]["count"] == len(tt)


@settings(max_examples=25, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(
    gaps=st.lists(st.integers(1, 30_000_000), min_size=1, max_size=60),
    split=st.integers(1, 20),
    start_at=st.integers(-50_000_000, 600_000_000),
    length=st.integers(0, 600_000_000),
    late=st.integers(0, 30),
)
def test_recorder_writes_exactly_the_window(tmp_path_factory, gaps, split, start_at, length, late):
    """The same window whether the start and stop were scheduled before the first block or
    only after ``late`` blocks had come (a start command that reached the client late)."""
    from acq_clients.recorder import RunRecorder
    from formats.frames import FrameBlock
    from formats.meta import Header

    t0 = 1_700_000_000_000_000_000
    t = t0 + np.cumsum(gaps)
    seq = np.arange(len(t))
    values = np.random.default_rng(len(t)).integers(1, 255, size=(len(t), 22)).astype(np.uint8)
    data = str(tmp_path_factory.mktemp("rec"))
    rec = RunRecorder(data, Header("cyberglove", [STREAM], client_id="g", session_id="s", run_id="run-001"), run=1)
    def schedule():
        rec.schedule_start(t0 + start_at, 0)
        rec.schedule_stop(t0 + start_at + length, 0)
    for k, i in enumerate(range(0, len(t), split)):  # blocks as the writer thread sees them
        if k == late:
            schedule()
        rec.write_blocks([FrameBlock(STREAM, t[i:i + split], seq[i:i + split], values[i:i + split])])
    if rec.start_client_ns is None:
        schedule()
        rec.write_blocks([])
    summary = rec.close()
    want = (t >= t0 + start_at) & (t < t0 + start_at + length)
    for sfx in ("xml", "mcap"):
        got = load(os.path.join(data, "s", "run-001", f"g.{sfx}")).streams[STREAM]
        np.testing.assert_array_equal(got.t_ns, t[want])
        np.testing.assert_array_equal(got.seq, seq[want])
        np.testing.assert_array_equal(got.values, values[want])
    written = summary.counts[STREAM].count if STREAM in summary.counts else 0
    assert written == want.sum()


def test_recorder_holds_only_the_last_seconds_before_the_start(tmp_path):
    from acq_clients.recorder import RunRecorder
    from acq_common.messages import START_HOLD_NS as HOLD_NS
    from formats.frames import FrameBlock
    from formats.meta import Header

    rec = RunRecorder(str(tmp_path), Header("cyberglove", [STREAM], client_id="g", session_id="s", run_id="run-001"),
                      run=1)
    period = 100_000_000
    t = 1_700_000_000_000_000_000 + period * np.arange(2 * HOLD_NS // period)
    values = np.ones((len(t), 22), dtype=np.uint8)
    for i in range(len(t)):
        rec.write_blocks([FrameBlock(STREAM, t[i:i + 1], np.arange(i, i + 1), values[i:i + 1])])
    rec.schedule_start(int(t[0]), 0)  # asks for everything: only the held last HOLD_NS can be there
    rec.write_blocks([])
    rec.close()
    got = load(tmp_path / "s" / "run-001" / "g.mcap").streams[STREAM].t_ns
    assert got[0] == t[-1] - HOLD_NS and got[-1] == t[-1]


def test_a_stop_scheduled_in_the_past_keeps_its_grace_from_when_it_came(tmp_path):
    """A stop whose instant has passed (the replay stops its runs at the last scheduled record)
    cuts at that instant but closes only a grace after it came: samples still in flight are kept."""
    from acq_clients.recorder import RunRecorder
    from formats.frames import FrameBlock
    from formats.meta import Header

    now = [1_700_000_000_000_000_000]
    rec = RunRecorder(str(tmp_path), Header("cyberglove", [STREAM], client_id="g", session_id="s", run_id="run-001"),
                      run=1, clock=lambda: now[0])
    grace = 300_000_000
    t = now[0] - 10_000_000 * np.arange(100)[::-1]  # the last second, every 10 ms, up to now
    rec.schedule_start(int(t[0]), 0)
    rec.write_blocks([FrameBlock(STREAM, t[:50], np.arange(50), np.ones((50, 22), np.uint8))])
    stop = int(t[80]) + 1  # 0.19 s ago
    rec.schedule_stop(stop, 0)
    assert not rec.due(grace)
    now[0] += grace - 1
    assert not rec.due(grace)  # a grace counted from the stop's instant ended 0.19 s ago
    rec.write_blocks([FrameBlock(STREAM, t[50:], np.arange(50, 100), np.ones((50, 22), np.uint8))])  # in flight
    now[0] += 1
    assert rec.due(grace)
    rec.close()
    got = load(tmp_path / "s" / "run-001" / "g.mcap").streams[STREAM].t_ns
    np.testing.assert_array_equal(got, t[:81])


def test_a_stop_that_came_after_samples_past_it_were_written_says_so(tmp_path):
    """A file cannot take back what it has written: a stop that reaches the client after it wrote
    samples from past the stop's instant (a saturated machine took it 0.6 s late) leaves them in
    the files, and the run's verdict says why, not only that there are too many samples: also
    when it comes while the writer writes a block it cut before the stop was known. A stop as
    late that came before any such sample was written still cuts exactly, and says nothing."""
    from acq_clients.recorder import RunRecorder
    from formats.coverage import judge_client
    from formats.frames import FrameBlock
    from formats.meta import Header

    period, n = 10_000_000, 100
    for case in ("written before", "came during the write", "nothing past it written"):
        written_past_stop = case != "nothing past it written"
        now = [1_700_000_000_000_000_000]
        data = tmp_path / case.replace(" ", "-")
        rec = RunRecorder(str(data), Header("cyberglove", [STREAM], client_id="g", session_id="s", run_id="run-001"),
                          run=1, clock=lambda: now[0])
        t = now[0] + period * np.arange(n)
        stop = int(t[40])  # 0.4 s after the start
        rec.schedule_start(int(t[0]), int(t[0]))

        def take_the_stop():
            now[0] = int(t[-1])  # 0.6 s late
            rec.schedule_stop(stop, stop)

        if case == "came during the write":  # the stop takes no lock a write holds: it can come mid-block
            first, write = rec.writers[0], rec.writers[0].write_block
            first.write_block = lambda block: (take_the_stop(), write(block))[1]
        upto = 100 if written_past_stop else 40  # what the writer had cut or written when the stop came
        rec.write_blocks([FrameBlock(STREAM, t[:upto], np.arange(upto), np.ones((upto, 22), np.uint8))])
        if rec.stop_client_ns is None:
            take_the_stop()
        rec.write_blocks([FrameBlock(STREAM, t[upto:], np.arange(upto, n), np.ones((n - upto, 22), np.uint8))])
        summary = rec.close()
        got = load(data / "s" / "run-001" / "g.mcap").streams[STREAM].t_ns
        cov = judge_client(start_ns=int(t[0]), stop_ns=stop, offset_ns=0, closed="clean",
                           streams={k: v.to_dict() for k, v in summary.counts.items()},
                           stop_late_ns=summary.to_dict().get("stop_late_ns", 0))
        if written_past_stop:
            np.testing.assert_array_equal(got, t)  # the 60 samples after the stop stay
            assert summary.stop_late_ns == now[0] - stop
            assert cov["verdict"] == "incomplete"
            assert "the stop reached the client 0.590 s after its instant: samples from after it were written " \
                   "by then and are in its files" in cov["reasons"]
        else:
            np.testing.assert_array_equal(got, t[:40])
            assert summary.stop_late_ns == 0 and "stop_late_ns" not in summary.to_dict()
            assert cov["verdict"] == "complete", cov


def test_ntp_status_from_a_real_chronyd_in_both_files(coord, start_client, tmp_path):
    from tests.support.chrony import ChronyServer, chronyd_missing_reason

    reason = chronyd_missing_reason()
    if reason:
        pytest.skip(reason)
    with ChronyServer(tmp_path / "chrony") as ntp:
        start_client("glove", ntp_server="127.0.0.1", ntp_port=ntp.port)
        assert coord.wait_for_clients(["glove"], 10)
        coord.run_start(at_s=0.2)
        coord.run_stop(at_s=0.5)
    for sfx in ("xml", "mcap"):
        rec = load(tmp_path / "glove" / "s1" / "run-001" / f"glove.{sfx}")
        ntp_records = [c for c in rec.clock if c.kind == "ntp"]
        assert [c.phase for c in ntp_records] == ["prepare", "stop"]
        for c in ntp_records:
            assert c.fields["server"]["ok"] and c.fields["server"]["stratum"] == 8
            assert abs(c.offset_ns) < 50_000_000  # one kernel clock on both sides
            assert "synchronised" in c.fields["kernel"]


def test_driver_bug_closes_the_run_with_an_error_and_client_keeps_serving(coord, tmp_path, router_endpoint):
    """A driver that emits a malformed frame (fault injected into the real CyberGlove driver)."""
    from formats.frames import Frame

    base = driver_class("cyberglove")

    class BuggyGlove(base):
        emitted = 0

        def _read_internal(self, timeout):
            frames = super()._read_internal(timeout)
            BuggyGlove.emitted += len(frames)
            if frames and BuggyGlove.emitted > 60:
                frames[0] = Frame(frames[0].stream, frames[0].t_ns, frames[0].seq, frames[0].values[:5])
            return frames

    with open_simulator("cyberglove", rate_hz=RATE) as sim:
        client = AcqClient(BuggyGlove(**sim.driver_config),
                           ClientOptions("bug", str(tmp_path / "bug"), ZenohSettings(connect=[router_endpoint])))
        stop_ev = threading.Event()
        t = threading.Thread(target=client.serve, args=(stop_ev,))
        t.start()
        try:
            assert coord.wait_for_clients(["bug"], 10)
            coord.run_start(at_s=0.1)
            assert coord.registry.wait(lambda c: c["bug"].status["state"] == messages.ERROR, 10)
            st = coord.registry.get("bug").status
            assert st["last_run"]["closed"] == "error" and "writer: ValueError" in st["error"]
            assert coord.call("bug", "ping")["id"] == "bug"
        finally:
            stop_ev.set()
            t.join(15)
    rec = load(tmp_path / "bug" / "s1" / "run-001" / "bug.mcap")
    assert rec.footer.closed == "error" and "writer: ValueError" in rec.footer.reason


def test_clients_sharing_one_session_each_serve_under_their_own_id(coord, tmp_path, router_endpoint):
    """Two clients served on one Zenoh session (as a process hosting many clients may):
    each is seen, answers, starts and records under its own id, and the session they were
    given is left open when they stop."""
    import zenoh

    sims = [open_simulator("cyberglove", rate_hz=RATE).start() for _ in range(2)]
    stop = threading.Event()
    with zenoh.open(ZenohSettings(connect=[router_endpoint]).client_config()) as shared:
        threads = []
        try:
            for cid, sim in zip(("left", "right"), sims):
                client = AcqClient(driver_class("cyberglove")(**sim.driver_config),
                                   ClientOptions(cid, str(tmp_path / cid), probe_period_s=1.0))
                threads.append(threading.Thread(target=client.serve, args=(stop, shared), name=f"serve-{cid}"))
                threads[-1].start()
            assert coord.wait_for_clients(["left", "right"], 10)
            assert {coord.call(c, "ping")["id"] for c in ("left", "right")} == {"left", "right"}
            res = coord.run_start(name="shared", at_s=0.5)
            assert all(res["clients"][c]["ok"] for c in ("left", "right")), res
            wait_until(lambda: all((coord.registry.get(c).status.get("run") or {}).get("state") == messages.RECORDING
                                   for c in ("left", "right")), 10, "both recording")
            out = coord.run_stop(at_s=0.3)
            assert all(out["clients"][c]["closed"] == "clean" for c in ("left", "right")), out
            for cid in ("left", "right"):
                rec = load(tmp_path / cid / "s1" / "run-001" / f"{cid}.mcap")
                assert rec.header.client_id == cid and len(rec.streams[STREAM].t_ns) > 0
        finally:
            stop.set()
            for t in threads:
                t.join(15)
            for sim in sims:
                sim.stop()
        assert not any(t.is_alive() for t in threads)
        shared.liveliness().declare_token("handle/still-open").undeclare()  # not closed by the clients


def test_an_abort_of_another_run_leaves_the_prepared_one(coord, start_client):
    """The coordinator's abort names its run: a client prepared for another run keeps it."""
    client = start_client("glove")
    assert coord.wait_for_clients(["glove"], 10)
    coord.call("glove", "prepare", session="s1", run=1)
    assert coord.call("glove", "abort", session="s1", run=2, reason="run 2 failed")["aborted"] is False
    assert client.state() == messages.PREPARED
    assert coord.call("glove", "abort", session="s1", run=1, reason="run 1 failed")["aborted"] is True
    assert client.state() == messages.IDLE and client.last_run.reason == "run 1 failed"
    assert coord.call("glove", "abort")["aborted"] is False  # nothing to abort, still answered
