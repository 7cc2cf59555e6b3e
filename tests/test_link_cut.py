"""A client's network link cut for 15 s in the middle of a run (hosts in network
namespaces): the client keeps recording, the coordinator declares it lost at lease
expiry and sees it again after the link is mended, the run is stopped normally,
and the files are complete — every sample, no hole, clean footers.

A second client on an unbroken link shows that the rest of the lab is not
disturbed.
"""

from __future__ import annotations

import threading
import time

import numpy as np
import pytest

from importers import load
from importers.align import align_recording
from tests.support.zenoh_router import wait_until
from tests.test_multihost import SESSION, NetLab, require_netns, run_counts

pytestmark = [pytest.mark.netns, pytest.mark.slow]

CUT_S = 15.0
RATE_HZ = 100.0
PERIOD_NS = int(1e9 / RATE_HZ)
CUT = ("c1", "h1", "cyberglove")  # client id, host, device
STEADY = ("c2", "h2", "sensing_can")


@pytest.fixture
def netlab(tmp_path):
    require_netns()
    with NetLab(tmp_path, ["coord", "h1", "h2"], subnet="10.231.21") as lab:
        yield lab


def _client(lab: NetLab, cid: str) -> dict:
    return lab.status().get("clients", {}).get(cid) or {}


def _count(client: dict, stream: str) -> int:
    return run_counts(client, [stream])[0]


def test_link_cut_for_15_s_mid_run(netlab):
    lab = netlab
    lab.start_server()
    for cid, host, device in (CUT, STEADY):
        lab.start_client(cid, host, device, "--probe-period", "1", rate_hz=RATE_HZ)
    ids = [CUT[0], STEADY[0]]
    lab.wait_states(ids, "idle", timeout=60)
    out = lab.operator("run", "start", "--name", "cut", "--at", "+0.5s")
    assert out.returncode == 0, out.stdout + out.stderr
    lab.wait_states(ids, "recording", timeout=20)
    stream = "cyberglove/joints"
    wait_until(lambda: _count(_client(lab, "c1"), stream) >= 100, 20, "1 s of samples before the cut", poll=0.3)

    mcap = lab.client_dir("c1") / SESSION / "run-001" / "c1.mcap"
    size_at_cut = mcap.stat().st_size
    lab.net.cut(CUT[1])
    cut_at, cut_ns = time.monotonic(), time.time_ns()
    try:
        # default lease (10 s): the coordinator notices within the cut
        wait_until(lambda: _client(lab, "c1").get("state") == "lost", CUT_S - 1, "c1 declared lost", poll=0.5)
        lost_after = time.monotonic() - cut_at
        steady = _client(lab, "c2")
        assert steady.get("state") == "recording" and steady.get("status_age_s", 99) < 3, steady
        # the client goes on recording to its own disk (flushed every second)
        wait_until(lambda: mcap.stat().st_size > size_at_cut + 5000, CUT_S - lost_after, "c1 to write during the cut")
        # the scenario: the cable stays out for the full 15 s
        threading.Event().wait(max(0.0, CUT_S - (time.monotonic() - cut_at)))
    finally:
        lab.net.mend(CUT[1])
    mended_at, mend_ns = time.monotonic(), time.time_ns()
    size_at_mend = mcap.stat().st_size

    def back() -> bool:
        c = _client(lab, "c1")
        return c.get("state") == "recording" and (c.get("status_age_s") or 99) < 2 and c.get("alive")
    wait_until(back, 40, "c1 seen recording again after the link is mended", poll=0.3)
    resync_s = time.monotonic() - mended_at
    seen = _count(_client(lab, "c1"), stream)
    wait_until(lambda: _count(_client(lab, "c1"), stream) > seen + 50, 10, "fresh counts from c1", poll=0.3)
    print(f"\nc1 lost {lost_after:.1f} s into the cut; status back {resync_s:.1f} s after mending")

    out = lab.operator("run", "stop", "--at", "+0.5s")
    assert out.returncode == 0, out.stdout + out.stderr
    assert out.stdout.count("closed clean") == 2, out.stdout
    run = lab.manifest()["runs"][0]
    assert run["state"] == "stopped"
    duration_ns = run["scheduled_stop_ns"] - run["scheduled_start_ns"]
    assert duration_ns > CUT_S * 1e9

    assert mcap.stat().st_size > size_at_mend
    for cid, _, device in (CUT, STEADY):
        for sfx in ("xml", "mcap"):
            rec = load(lab.client_dir(cid) / SESSION / "run-001" / f"{cid}.{sfx}")
            _check_complete(rec, f"{cid}.{sfx}", duration_ns, run["clients"][cid], (cut_ns, mend_ns))
    rec = align_recording(load(mcap))
    assert abs(rec.clock_fit.offset_ns) < 2_000_000, rec.clock_fit  # same kernel clock: offset ~0
    probes = [r for r in rec.clock if r.kind == "offset"]
    assert any(r.phase == "stop" for r in probes)
    gaps = np.diff(sorted(r.t_ns for r in probes))
    assert gaps.max() > (CUT_S - 2) * 1e9, "no probe should succeed while the link is cut"


def _check_complete(rec, what: str, duration_ns: int, manifest_entry: dict, cut: tuple[int, int]) -> None:
    """Every sample there: count, seq, footer and manifest agree; the cut window is full.

    Sample times are read-time stamps, so a loaded machine bunches some of them
    (a few hundred ms late, then back-dated); seq continuity is what proves no
    sample was lost, the count inside the cut window that recording went on.
    """
    assert rec.footer is not None and rec.footer.closed == "clean", f"{what}: {rec.footer}"
    assert rec.footer.dropped == 0 and rec.footer.parse_errors == 0, f"{what}: {rec.footer}"
    assert manifest_entry["closed"] == "clean" and manifest_entry["dropped"] == 0, manifest_entry
    expected = RATE_HZ * duration_ns / 1e9
    for name, s in rec.streams.items():
        n = len(s)
        assert abs(n - expected) <= 2 + 0.005 * expected, f"{what} {name}: {n} samples, expected ~{expected:.0f}"
        assert rec.footer.streams[name].count == n
        assert manifest_entry["counts"][name]["count"] == n
        assert np.all(np.diff(s.seq) == 1), f"{what} {name}: gap in seq"
        dt = np.diff(s.t_ns)
        assert dt.min() > 0 and dt.max() < 1_000_000_000, f"{what} {name}: a {dt.max() / 1e6:.0f} ms pause"
        in_cut = int(np.sum((s.t_ns >= cut[0]) & (s.t_ns < cut[1])))
        want = RATE_HZ * (cut[1] - cut[0]) / 1e9
        assert abs(in_cut - want) <= 5 + 0.02 * want, f"{what} {name}: {in_cut} samples in the cut, expected ~{want:.0f}"
