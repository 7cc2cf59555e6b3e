"""Nothing lost silently: a device unplugged (mid-run or idle), replaced by another unit, late or early,
with real processes, real ptys and a real Zenoh router.

A serial device's port is a symbolic link to the simulator's pty, as ``/dev/ttyUSB0`` is
to whatever adapter is plugged in: unplugging closes the simulator (its pty goes away),
plugging back in points the link at a new simulator's pty.
"""

from __future__ import annotations

import json
import os
import time

import numpy as np

from importers import load
from replay.simulators import open_simulator
from tests.support.zenoh_router import handle, lab, procs, wait_until  # noqa: F401  (fixtures)

STREAM = "cyberglove/joints"
AWAY_S = 1.5  # how long the device stays unplugged


def _status(lab) -> dict:
    code, out, err = handle("status", "--connect", lab.endpoint, "--json", "--timeout", "5")
    assert code == 0, err
    return json.loads(out)


def _client(lab, cid="glove") -> dict:
    return _status(lab)["clients"].get(cid) or {}


def _dev_state(lab, cid="glove") -> str:
    return (_client(lab, cid).get("status") or {}).get("device_state", "")


def _received(lab, cid="glove") -> int:
    return (_client(lab, cid).get("status") or {}).get("received", {}).get(STREAM, 0)


class Socket:
    """A stable port path (a symlink) with a simulator that can be unplugged and replaced."""

    def __init__(self, tmp_path, **sim_options):
        self.path = str(tmp_path / "ttyGLOVE")
        self.sim = None
        self.plug(**sim_options)

    def plug(self, **options):
        self.sim = open_simulator("cyberglove", rate_hz=100, **options).start()
        tmp = self.path + ".new"
        os.symlink(self.sim.driver_config["port"], tmp)
        os.replace(tmp, self.path)
        return self.sim

    def unplug(self):
        if os.path.lexists(self.path):
            os.remove(self.path)
        self.sim.stop()

    @property
    def driver_config(self):
        return {"port": self.path}

    def stop(self):
        if self.sim is not None:
            self.sim.stop()
        if os.path.lexists(self.path):
            os.remove(self.path)


def _start(lab, tmp_path, *extra, **sim_options) -> Socket:
    sock = Socket(tmp_path, **sim_options)
    lab.sims["glove"] = sock  # stopped with the lab
    lab.start_server()
    lab.start_client("glove", *extra)
    wait_until(lambda: _client(lab).get("state") == "idle" and _dev_state(lab) == "open", 15, "glove idle, device open")
    return sock


def _record_a_while(lab, n=100):
    assert handle("run", "start", "--connect", lab.endpoint, "--at", "+0.2s")[0] == 0
    wait_until(lambda: _client(lab).get("state") == "recording", 10, "recording")
    base = _received(lab)
    wait_until(lambda: _received(lab) > base + n, 10, f"{n} samples")


def _files(lab, run="run-001"):
    return [os.path.join(lab.client_dir("glove"), "s1", run, f"glove.{sfx}") for sfx in ("xml", "mcap")]


def _run(lab, number=1) -> dict:
    return json.load(open(os.path.join(lab.server_dir, "s1", "session.json")))["runs"][number - 1]


def test_unplug_mid_run_is_an_outage_the_run_is_incomplete(lab, tmp_path):
    sock = _start(lab, tmp_path)
    _record_a_while(lab)
    sock.unplug()
    t_unplug = time.time_ns()
    wait_until(lambda: _dev_state(lab) == "lost", 10, "the device seen lost")
    code, out, _ = handle("status", "--connect", lab.endpoint)
    assert code == 0 and "device lost since" in out and "reconnecting" in out, out
    time.sleep(max(0.0, AWAY_S - (time.time_ns() - t_unplug) / 1e9))  # the device stays away this long
    sock.plug()
    base = _received(lab)
    wait_until(lambda: _dev_state(lab) == "streaming" and _received(lab) > base + 100, 15, "samples again")
    code, out, err = handle("run", "stop", "--connect", lab.endpoint, "--at", "+0.2s")
    assert code == 3, out + err
    assert "glove" in out and "incomplete" in out and "device outage" in out, out
    cov = _run(lab)["clients"]["glove"]["coverage"]
    assert cov["verdict"] == "incomplete"
    [lost] = [o for o in _run(lab)["clients"]["glove"]["outages"] if o["kind"] == "device_lost"]
    assert lost["end_ns"] is not None
    assert lost["lost_ns"] >= AWAY_S * 1e9, lost  # at least the time it was unplugged
    assert lost["lost_ns"] < (AWAY_S + 4.0) * 1e9, lost  # (+ the silence before it was declared lost)
    for path in _files(lab):
        rec = load(path)
        t = rec.streams[STREAM].t_ns
        hole = int(np.diff(t).max())
        assert hole >= AWAY_S * 1e9, f"{path}: the outage is not in the samples"
        # the outage is an event of the file: from the last sample before to the first after
        [ev] = rec.outages
        assert ev.kind == "device_lost" and ev.end_ns is not None and "went away" in ev.text, ev
        assert ev.t_ns in t and ev.end_ns in t and ev.end_ns - ev.t_ns == hole
        assert [e.kind for e in rec.events] == ["device_lost", "device_reconnected"]
        assert rec.footer.events == 2 and rec.footer.outage_ns == ev.end_ns - ev.t_ns
        # the file's own gaps and events are found by inspect
        code, out, err = handle("inspect", path, "--json")
        assert code == 0, err
        report = json.loads(out)
        gaps = report["streams"][STREAM]["gap_list"]
        assert any(g["end_ns"] - g["start_ns"] >= AWAY_S * 1e9 for g in gaps), gaps
        assert [e["kind"] for e in report["events"]] == ["device_lost", "device_reconnected"]
        assert any(i.startswith("device_lost") for i in report["issues"]), report["issues"]


def test_unplug_while_idle_then_replug_next_run_records(lab, tmp_path):
    sock = _start(lab, tmp_path)
    sock.unplug()
    wait_until(lambda: _dev_state(lab) == "lost", 10, "an idle unplug to be seen")
    sock.plug()
    wait_until(lambda: _dev_state(lab) == "open", 10, "the device reopened while idle")
    _record_a_while(lab)
    code, out, err = handle("run", "stop", "--connect", lab.endpoint, "--at", "+0.2s")
    assert code == 0, out + err
    assert " complete " in out
    for path in _files(lab):
        assert len(load(path).streams[STREAM].t_ns) > 100


def test_prepare_while_unplugged_is_refused_and_leaves_no_file(lab, tmp_path):
    sock = _start(lab, tmp_path)
    sock.unplug()
    wait_until(lambda: _dev_state(lab) == "lost", 10, "an idle unplug to be seen")
    code, out, err = handle("run", "start", "--connect", lab.endpoint, "--at", "+0.2s")
    assert code != 0 and "not connected" in out + err, out + err
    assert not any(os.path.exists(p) for p in _files(lab))


def test_another_unit_on_replug_is_refused_and_recorded(lab, tmp_path):
    sock = _start(lab, tmp_path)
    _record_a_while(lab)
    sock.unplug()
    wait_until(lambda: _dev_state(lab) == "lost", 10, "the device seen lost")
    sock.plug(serial="SIM-0002")  # another glove on the same port
    wait_until(lambda: "different unit" in (_client(lab).get("status") or {}).get("device_error", ""), 10,
               "the other glove refused")
    n = _received(lab)
    code, out, err = handle("run", "stop", "--connect", lab.endpoint, "--at", "+0.2s")
    assert code == 3 and "refused" in out, out + err
    outages = _run(lab)["clients"]["glove"]["outages"]
    [refused] = [o for o in outages if o["kind"] == "device_refused"]
    assert "SIM-0002" in refused["detail"]["found"]["identity"]
    assert "SIM-0001" in refused["detail"]["expected"]["identity"]
    assert _received(lab) == n  # nothing of the other glove was taken
    for path in _files(lab):
        rec = load(path)
        assert "SIM-0001" in rec.header.device_info["identity"]
        kinds = [e.kind for e in rec.events]
        assert kinds == ["device_refused", "device_lost"], kinds  # the outage never ended: written at the close
        refused, lost = rec.events
        assert "SIM-0002" in refused.detail["found"]["identity"] and lost.end_ns is None
        assert rec.streams[STREAM].t_ns[-1] == lost.t_ns  # nothing after the last sample of the right glove


def test_another_unit_is_recorded_when_the_client_accepts_it(lab, tmp_path):
    sock = _start(lab, tmp_path, "--accept-other-device")
    sock.unplug()
    wait_until(lambda: _dev_state(lab) == "lost", 10, "the device seen lost")
    sock.plug(serial="SIM-0002")
    wait_until(lambda: _dev_state(lab) == "open", 10, "the other glove accepted")
    _record_a_while(lab)
    code, out, err = handle("run", "stop", "--connect", lab.endpoint, "--at", "+0.2s")
    assert code == 0, out + err


def test_late_start_and_early_end_are_flagged(lab, tmp_path):
    # The glove begins sending about 1 s after the run's start, and stops for good after 200
    # records: the run's first sample is late, its last early.
    sock = _start(lab, tmp_path, schedule=lambda k: k / 100 if k < 200 else None)
    start_in = 0.2
    sock.sim.anchor = time.monotonic() + start_in + 1.2
    assert handle("run", "start", "--connect", lab.endpoint, "--at", f"+{start_in}s")[0] == 0
    wait_until(lambda: _received(lab) >= 200, 15, "the 200 records")
    code, out, err = handle("run", "stop", "--connect", lab.endpoint, "--at", "+2s")
    assert code == 3, out + err
    assert "late first sample" in out and "early last sample" in out, out
    per = _run(lab)["clients"]["glove"]["coverage"]["streams"][STREAM]
    assert 0.5 < per["late_first_s"] < 2.0 and per["early_last_s"] > 1.5, per
