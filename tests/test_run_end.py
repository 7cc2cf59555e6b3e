"""Every run ends on every client, and a client ends fast, whatever the network does
(hosts in network namespaces, a real router, CyberGlove simulators on real ptys).

- A stop given while a client's link is cut gets no reply: the coordinator keeps it as
  owed and delivers it once the link is mended; the client closes its files at the stop's
  instant, names the samples written past it, and the run's record says how late.
- SIGTERM to a client whose link has gone silent closes its files first and exits 0 within
  2 s (on a loaded machine).
"""

from __future__ import annotations

import os
import signal
import time

import numpy as np
import pytest

from importers import load
from tests.support.zenoh_router import wait_until
from tests.test_multihost import SESSION, NetLab, require_netns, run_counts

pytestmark = [pytest.mark.netns, pytest.mark.slow]

RATE_HZ = 100.0
STREAM = "cyberglove/joints"
SHUTDOWN_LIMIT_S = 2.0  # the product's requirement: a client ends within 2 s of SIGTERM


@pytest.fixture
def netlab(tmp_path):
    require_netns()
    with NetLab(tmp_path, ["coord", "h1"], subnet="10.231.127") as lab:
        yield lab


def _recording(lab: NetLab, cid: str) -> None:
    lab.start_server()
    lab.start_client(cid, "h1", "cyberglove", "--probe-period", "1", rate_hz=RATE_HZ)
    lab.wait_states([cid], "idle", timeout=60)
    out = lab.operator("run", "start", "--at", "+0.5s")
    assert out.returncode == 0, out.stdout + out.stderr
    lab.wait_states([cid], "recording", timeout=20)
    wait_until(lambda: run_counts(lab.status()["clients"][cid], [STREAM])[0] >= 100, 20, "1 s of samples",
               poll=0.3)


def test_a_stop_during_a_cut_is_delivered_after_the_mend(netlab):
    lab = netlab
    _recording(lab, "c1")
    lab.net.cut("h1")
    try:
        out = lab.operator("run", "stop", "--at", "+0.5s")
    finally:
        lab.net.mend("h1")
    mended_ns = time.time_ns()
    assert out.returncode == 3, out.stdout + out.stderr
    assert "owed" in out.stdout, out.stdout
    run = lab.manifest()["runs"][0]
    assert run["state"] == "stopped" and run["clients"]["c1"]["owed"]["op"] == "stop"
    stop_ns = run["scheduled_stop_ns"]

    def delivered() -> dict | None:
        entry = lab.manifest()["runs"][0]["clients"]["c1"]
        return entry if "stop_delivered" in entry else None
    wait_until(delivered, 60, "the owed stop delivered after the mend", poll=0.5)
    entry = delivered()
    late = entry["stop_delivered"]
    assert entry["closed"] == "clean" and "owed" not in entry, entry
    assert late["t_ns"] >= mended_ns and late["late_ns"] == late["t_ns"] - stop_ns
    # the client names the samples written past the instant: it took the stop that late
    assert 0 < entry["stop_late_ns"] <= late["late_ns"] + 1_000_000_000, entry
    assert "after its instant" in " ".join(entry["coverage"]["reasons"])
    assert lab.status()["clients"]["c1"]["state"] == "idle"

    folder = lab.client_dir("c1") / SESSION / "run-001"
    for sfx in ("xml", "mcap"):
        rec = load(folder / f"c1.{sfx}")
        assert rec.footer.closed == "clean", rec.footer
        t = rec.streams[STREAM].t_ns
        # same kernel clock: device time and the coordinator's agree to well within a period
        within = t[(t >= run["scheduled_start_ns"]) & (t < stop_ns)]
        want = RATE_HZ * (stop_ns - run["scheduled_start_ns"]) / 1e9
        assert abs(len(within) - want) <= 2 + 0.005 * want, (len(within), want)
        assert np.all(np.diff(rec.streams[STREAM].seq) == 1)
        # the files end where the stop reached the client, not later (before: recorded on without end)
        assert t[-1] <= late["t_ns"] + 1_000_000_000, (t[-1] - late["t_ns"]) / 1e9
        # and they name the samples from the instant on: an event from the stop to when it came
        ev = [e for e in rec.events if e.kind == "stop_late"]
        assert len(ev) == 1 and ev[0].detail["stop_ns"] == stop_ns and ev[0].detail["late_ns"] == entry["stop_late_ns"]
        assert int(np.sum(t >= ev[0].t_ns)) > 0 and t[-1] <= ev[0].end_ns + 1_000_000_000
    out = lab.operator("run", "start", "--at", "+0.5s")  # the client is free for the next run
    assert out.returncode == 0, out.stdout + out.stderr


def test_sigterm_under_a_silent_cut_exits_0_within_2_s_files_closed(netlab, busy):
    lab = netlab
    _recording(lab, "c1")
    client = lab.clients["c1"]
    lab.net.cut("h1")
    try:
        time.sleep(3.0)  # the scenario: the link has been silent for a while (statuses queue up unsent)
        t0 = time.monotonic()
        os.kill(client.pid, signal.SIGTERM)
        code = client.p.wait(timeout=30)
        took = time.monotonic() - t0
    finally:
        lab.net.mend("h1")
    log = client.log()
    print(f"\nclient exit {code} {took:.2f} s after SIGTERM under a silent cut")
    assert code == 0, log[-3000:]
    assert "Traceback" not in log, log[-3000:]
    assert took < SHUTDOWN_LIMIT_S, f"{took:.2f} s"
    folder = lab.client_dir("c1") / SESSION / "run-001"
    for sfx in ("xml", "mcap"):
        rec = load(folder / f"c1.{sfx}")  # strict: the footer is there
        assert rec.footer is not None and rec.footer.closed == "aborted", rec.footer
        assert len(rec.streams[STREAM]) >= 100
