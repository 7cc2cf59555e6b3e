"""Several routers, one lab: the coordinator's router and two room routers peered with each
other in network namespaces, each client connected only to its room's router. A run is
started, recorded and collected across the router hops; the files begin and end at the
scheduled instants and the clients' clock estimates (probed through the hop) stay tight.

    coord (coordinator, router) <-- room1 router <-- glove (h1), grip (h3)
          ^                            ^
          +------ room2 router --------+   <-- can (h2)
"""

from __future__ import annotations

import numpy as np
import pytest

from importers import load, load_session
from tests.support.zenoh_router import first_instant, wait_until
from tests.test_multihost import SESSION, ZENOH_PORT, NetLab, require_netns

pytestmark = [pytest.mark.netns, pytest.mark.slow]

RATE_HZ = 100.0
PERIOD_NS = int(1e9 / RATE_HZ)
SLACK_NS = 25_000_000  # read latency and clock error on a loaded 2-core machine, on top of one period
ROOMS = {"room1": ["glove", "grip"], "room2": ["can"]}
CLIENTS = {"glove": ("h1", "cyberglove"), "grip": ("h3", "tekscan"), "can": ("h2", "sensing_can")}


class RoomLab(NetLab):
    """NetLab with room routers: each client connects to its room's router, not the coordinator."""

    def addr(self, host: str) -> str:
        return f"tcp/{self.net.addr[host]}:{ZENOH_PORT}"

    def start_router(self, room: str, *peers: str):
        connect = [a for p in peers for a in ("--connect", self.addr(p))]
        # the namespaces' private network, without credentials (tests/test_security.py has those)
        p = self._start(room, ["router", "--listen", self.addr(room), "--insecure-open-network", *connect],
                        f"{room}.log")
        p.wait_log("router ready", timeout=30)
        return p

    def start_room_client(self, cid: str, room: str):
        from replay.simulators import open_simulator

        host, device = CLIENTS[cid]
        sim = self.sims[cid] = open_simulator(device, rate_hz=RATE_HZ).start()
        args = ["client", device, "--id", cid, "--connect", self.addr(room), "--data", str(self.client_dir(cid)),
                "--port", sim.driver_config["port"], "--rate", f"{RATE_HZ:g}", "--probe-period", "1"]
        self.clients[cid] = self._start(host, args, f"{cid}.log")


@pytest.fixture
def roomlab(tmp_path):
    require_netns()
    with RoomLab(tmp_path, ["coord", "room1", "room2", "h1", "h2", "h3"], subnet="10.231.31") as lab:
        yield lab


def test_run_across_peered_room_routers(roomlab):
    lab = roomlab
    lab.start_server()
    lab.start_router("room1", "coord")
    lab.start_router("room2", "coord", "room1")  # peered with both: a mesh, not a chain
    for room, cids in ROOMS.items():
        for cid in cids:
            lab.start_room_client(cid, room)
    lab.wait_states(CLIENTS, "idle", timeout=60)
    wait_until(lambda: all(((lab.status()["clients"][c].get("status") or {}).get("clock")) for c in CLIENTS), 30,
               "clock estimates of every client through its router", poll=0.3)

    out = lab.operator("run", "start", "--name", "rooms", "--at", "+1s")
    assert out.returncode == 0, out.stdout + out.stderr
    assert all(f"{c:<16} ok" in out.stdout for c in CLIENTS), out.stdout  # one line per client
    lab.wait_states(CLIENTS, "recording", timeout=20)

    def enough() -> bool:
        clients = lab.status().get("clients", {})
        return all(min(((clients[c]["status"].get("run") or {}).get("counts") or {"x": {"count": 0}}).values(),
                       key=lambda v: v["count"])["count"] >= 150 for c in CLIENTS)
    wait_until(enough, 30, "150 samples from every client", poll=0.3)
    out = lab.operator("run", "stop", "--at", "+0.5s")
    assert out.returncode == 0 and out.stdout.count("closed clean") == len(CLIENTS), out.stdout + out.stderr
    out = lab.operator("collect")
    assert out.returncode == 0 and f"{2 * len(CLIENTS)} copied;" in out.stdout, out.stdout + out.stderr

    run_meta = lab.manifest()["runs"][0]
    start, stop = run_meta["scheduled_start_ns"], run_meta["scheduled_stop_ns"]
    session = load_session(lab.server_dir / SESSION)
    run = session[1]
    assert sorted(run.clients) == sorted(CLIENTS) and not session.problems
    grid = {}
    for cid in CLIENTS:
        rec = run[cid]
        collected = lab.server_dir / SESSION / "run-001" / f"{cid}.mcap"
        assert collected.read_bytes() == (lab.client_dir(cid) / SESSION / "run-001" / f"{cid}.mcap").read_bytes()
        assert rec.footer.closed == "clean" and rec.footer.dropped == 0
        offsets = [r for r in rec.clock if r.kind == "offset"]
        assert offsets and all(0 <= r.error_ns < 10_000_000 for r in offsets), offsets  # probed across the hop
        for name, s in rec.streams.items():
            assert np.all(np.diff(s.seq) == 1), f"{cid} {name}: gap"
            grid[f"{cid} {name}"] = first_instant(s.t_ns, s.seq, PERIOD_NS)
            assert start - 10_000_000 <= int(s.t_ns[0]) < start + PERIOD_NS + SLACK_NS, f"{cid} {name} first"
            assert stop - PERIOD_NS - SLACK_NS < int(s.t_ns[-1]) < stop + 5_000_000, f"{cid} {name} last"
        assert load(run.alternates[cid]).footer.closed == "clean"
    spread = max(grid.values()) - min(grid.values())
    assert spread <= PERIOD_NS + SLACK_NS, f"first samples {spread / 1e6:.1f} ms apart across the rooms"
