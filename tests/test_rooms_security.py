"""A lab over two rooms as secure as one: mutual TLS and roles.toml at every router, in network namespaces.

    coord (coordinator + its router) <--- room-a router <--- ha: glove client, alice, screen, stranger
                                     <--- room-b router <--- hb: can client, cube (a rogue), bob

Every router enforces the same roles.toml; the coordinator's router gives each room's link only
what the names of that room may do. A run is recorded across both rooms while: every role is
checked through a room router and directly (the matrix of tests/test_security.py); a rogue with
a valid client credential in room B answers ``coord/time``, forges another client's status and
sends operator commands; an operator is revoked (roles.toml edited, SIGHUP to the room router)
and refused from then on. The run completes, both rooms' files are whole and on the
coordinator's time, and the coordinator's audit log holds the commands and refusals it saw.
"""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time

import numpy as np
import pytest

from acq_server.access import Roles
from acq_server.credentials import init_lab, issue
from importers import load, load_session
from tests.support.zenoh_router import REPO
from tests.test_multihost import SESSION, ZENOH_PORT, NetLab, require_netns

pytestmark = [pytest.mark.netns, pytest.mark.slow]

SUBNET = "10.231.47"
RATE_HZ = 100.0
PERIOD_NS = int(1e9 / RATE_HZ)
SLACK_NS = 25_000_000  # read latency and clock error on a loaded 2-core machine, on top of one period
CLIENTS = {"glove": ("ha", "room-a", "cyberglove"), "can": ("hb", "room-b", "sensing_can")}
ROOMS = {"room-a": ["glove", "alice", "screen"], "room-b": ["can", "cube", "bob"]}
# what each credential may do (tests/test_security.py's ALLOWED, with mutual TLS)
ALLOWED = {
    "alice": {"status", "cmd", "live", "presence"},   # operator
    "screen": {"status", "live", "presence"},         # viewer
    "cube": set(),                                     # another client: only its own keys
    "stranger": set(),                                 # a certificate of the lab CA without a role
}

# One credential's checks, run in a namespace: prints one JSON object of what it could do.
PROBE = r"""
import json, sys, time
import zenoh
from acq_common import messages
from acq_common.zenoh_config import ZenohSettings

ep, ca, cert, key, rogue_for = sys.argv[1:6]
s = ZenohSettings(connect=[ep], tls_root_ca=ca, tls_certificate=cert, tls_private_key=key, tls_mtls=True)
k = messages.Keys()
out, calls = {}, []

def can(key_, op, **f):
    try:
        messages.call(z, key_, op, timeout=3, **f)
        return True
    except messages.RefusedError:
        return False
    except messages.RemoteError:
        return True  # answered: the command reached its target

def rogue(q):
    calls.append(str(q.key_expr))
    t = time.time_ns() + 5 * 10**9
    q.reply(q.key_expr, messages.encode({"ok": True, "t2": t, "t3": t, "id": "glove"}))

with zenoh.open(s.client_config(wait=False)) as z:
    out["status"] = can(k.coord_status, "status")
    out["cmd"] = can(k.coord_cmd, "note", text="probe")
    out["abort"] = can(k.client_cmd("glove"), "abort", reason="pwned")
    out["files"] = can(k.client_files("can"), "list", session="s1")
    ents = [z.declare_queryable(k.time, rogue), z.declare_queryable(k.coord_cmd, rogue),
            z.declare_queryable(k.client_cmd("glove"), rogue), z.liveliness().declare_token(k.client("ghost"))]
    forged = z.declare_publisher(k.client_status(rogue_for))
    sub = z.declare_subscriber(k.live_any(), zenoh.handlers.RingChannel(64))
    seen = []
    tokens = z.liveliness().declare_subscriber(k.clients_any, lambda t: seen.append(str(t.key_expr)), history=True)
    t_end = time.monotonic() + 3.0  # the clients publish live data at 10 Hz and probe the time every second
    live = False
    while time.monotonic() < t_end:
        forged.put(messages.encode({"id": rogue_for, "state": "error", "error": "pwned"}))
        live = live or sub.try_recv() is not None
        time.sleep(0.1)
    out["live"] = live
    out["presence"] = any(not x.endswith("/ghost") for x in seen)
    out["rogue_calls"] = calls
    for e in [*ents, forged, sub, tokens]:
        e.undeclare()
print(json.dumps(out), flush=True)
"""

STATUS_READER = r"""
import json, sys
import zenoh
from acq_common import messages
from acq_common.zenoh_config import ZenohSettings

ep, ca, cert, key = sys.argv[1:5]
s = ZenohSettings(connect=[ep], tls_root_ca=ca, tls_certificate=cert, tls_private_key=key, tls_mtls=True)
with zenoh.open(s.client_config(wait=False)) as z:
    print("ready", flush=True)
    for _ in sys.stdin:
        try:
            reply = messages.call(z, messages.Keys().coord_status, "status", timeout=5)
        except Exception as exc:
            reply = {"error": f"{type(exc).__name__}: {exc}"}
        print(json.dumps(reply), flush=True)
"""


class SecureRooms(NetLab):
    """The coordinator and two room routers, every link mutual TLS with the lab's certificates."""

    def __init__(self, tmp, hosts, subnet) -> None:
        super().__init__(tmp, hosts, subnet)
        self.creds = str(tmp / "creds")
        self.routers = {}

    def __enter__(self) -> "SecureRooms":
        super().__enter__()
        try:
            self._credentials()
        except BaseException:
            self.close()  # the namespaces and the host's blackhole route too
            raise
        return self

    def _credentials(self) -> None:
        self.endpoint = self.addr("coord")
        init_lab(self.creds)
        issue(self.creds, "coordinator", "coordinator", hosts=[self.net.addr["coord"]])
        for name, role in (("glove", "client"), ("can", "client"), ("cube", "client"), ("alice", "operator"),
                           ("bob", "operator"), ("carol", "operator"), ("screen", "viewer"), ("stranger", "viewer")):
            issue(self.creds, name, role)
        for room, members in ROOMS.items():
            issue(self.creds, room, "router", hosts=[self.net.addr[room]], members=members)
        self.drop_name("stranger")  # a valid certificate of the lab CA that roles.toml does not name

    def drop_name(self, name: str) -> None:
        """Take ``name`` out of roles.toml (and of its room), as a lab revokes it."""
        roles = Roles.load(self.pem("roles.toml"))
        del roles.names[name]
        roles.rooms = {r: [m for m in ms if m != name] for r, ms in roles.rooms.items()}
        roles.save(self.pem("roles.toml"))

    def pem(self, name: str) -> str:
        return os.path.join(self.creds, name)

    def addr(self, host: str) -> str:
        return f"tls/{self.net.addr[host]}:{ZENOH_PORT}"

    def tls(self, name: str) -> list[str]:
        return ["--mtls", "--tls-ca", self.pem("ca.pem"), "--tls-cert", self.pem(f"{name}.pem"),
                "--tls-key", self.pem(f"{name}.key")]

    def start_server(self, *extra: str):
        self.server = self._start("coord", ["server", "--listen", self.endpoint, "--data", str(self.server_dir),
                                            "--session", SESSION, "--roles", self.pem("roles.toml"),
                                            *self.tls("coordinator"), *extra], "server.log")
        self.server.wait_log("coordinator ready", timeout=30)
        return self.server

    def start_router(self, room: str):
        p = self.routers[room] = self._start(room, ["router", "--listen", self.addr(room), "--connect", self.endpoint,
                                                    "--roles", self.pem("roles.toml"), *self.tls(room)], f"{room}.log")
        p.wait_log("router ready", timeout=30)
        return p

    def start_room_client(self, cid: str):
        from replay.simulators import open_simulator

        host, room, device = CLIENTS[cid]
        sim = self.sims[cid] = open_simulator(device, rate_hz=RATE_HZ).start()
        args = ["client", device, "--id", cid, "--connect", self.addr(room), "--data", str(self.client_dir(cid)),
                "--port", sim.driver_config["port"], "--rate", f"{RATE_HZ:g}", "--probe-period", "1", *self.tls(cid)]
        self.clients[cid] = self._start(host, args, f"{cid}.log")

    def as_(self, name: str, host: str, via: str, *args: str) -> subprocess.CompletedProcess:
        """``handle ARGS`` with ``name``'s certificate, on ``host``, connected to ``via``'s router."""
        return self.net.run(host, [sys.executable, "-m", "acq_console.main", *args, "--connect", self.addr(via),
                                   "--timeout", "5", *self.tls(name)],
                            capture_output=True, text=True, cwd=REPO, timeout=60)

    def operator(self, *args: str, timeout: float = 60) -> subprocess.CompletedProcess:
        return self.as_("alice", "coord", "coord", *args)

    def probe(self, name: str, host: str, via: str, rogue_for: str = "glove") -> dict:
        out = self.net.run(host, [sys.executable, "-c", PROBE, self.addr(via), self.pem("ca.pem"),
                                  self.pem(f"{name}.pem"), self.pem(f"{name}.key"), rogue_for],
                           capture_output=True, text=True, cwd=REPO, timeout=90)
        assert out.returncode == 0, out.stderr[-2000:]
        return json.loads(out.stdout.strip().splitlines()[-1])

    def status(self) -> dict:
        if self._reader is None:
            self._reader = self.net.popen("coord", [sys.executable, "-c", STATUS_READER, self.endpoint,
                                                    self.pem("ca.pem"), self.pem("screen.pem"), self.pem("screen.key")],
                                          cwd=REPO, stdin=subprocess.PIPE, stdout=subprocess.PIPE, bufsize=0)
            assert self._readline(30) == b"ready\n", "the status reader did not start"
        self._reader.stdin.write(b"\n")
        reply = json.loads(self._readline(10) or b"{}")
        return {} if "error" in reply else reply

    def audit(self) -> list[dict]:
        with open(self.server_dir / SESSION / "audit.jsonl", encoding="utf-8") as f:
            return [json.loads(line) for line in f]


@pytest.fixture(scope="module")
def rooms(tmp_path_factory):
    require_netns()
    tmp = tmp_path_factory.mktemp("secure-rooms")
    with SecureRooms(tmp, ["coord", "room-a", "room-b", "ha", "hb"], subnet=SUBNET) as lab:
        lab.start_server()
        for room in ROOMS:
            lab.start_router(room)
        for cid in CLIENTS:
            lab.start_room_client(cid)
        lab.wait_states(CLIENTS, "idle", timeout=60)
        lab.wait(lambda: all(((lab.status()["clients"][c].get("status") or {}).get("clock")) for c in CLIENTS),
                 30, "clock estimates of every client through its router", poll=0.3)
        out = lab.operator("run", "start", "--name", "guarded", "--at", "+1s")
        assert out.returncode == 0, out.stdout + out.stderr
        lab.wait_states(CLIENTS, "recording", timeout=20)
        yield lab


def _can(result: dict) -> set[str]:
    return {k for k in ("status", "cmd", "live", "presence", "abort", "files") if result[k]}


def _untouched(lab: SecureRooms) -> None:
    clients = lab.status()["clients"]
    for cid in CLIENTS:
        st = clients[cid]
        assert st["alive"] and st["state"] == "recording" and (st.get("status") or {}).get("error") != "pwned", st
        assert ((st.get("status") or {}).get("clock") or {}).get("jumps", 0) == 0, st
    assert "ghost" not in clients


@pytest.mark.parametrize("name", list(ALLOWED))
def test_role_through_a_room_router_as_directly(rooms, name):
    via_room = rooms.probe(name, "ha", "room-a")
    direct = rooms.probe(name, "coord", "coord")
    assert _can(via_room) == ALLOWED[name], via_room
    assert _can(direct) == ALLOWED[name], direct
    assert via_room["rogue_calls"] == [] and direct["rogue_calls"] == []
    _untouched(rooms)


def test_a_room_link_carries_only_its_rooms_rights():
    """The coordinator's router gives room-a's link the rules of room-a's names and the queryable
    declarations they may ask: nothing of room-b's clients, nothing of the coordinator's."""
    from acq_server.access import acl_config

    roles = Roles()
    for name, role in (("coordinator", "coordinator"), ("glove", "client"), ("can", "client"), ("alice", "operator"),
                       ("room-a", "router"), ("room-b", "router"), ("room-c", "router")):
        roles.add(name, role)
    roles.set_room("room-a", ["glove", "alice"])
    roles.set_room("room-b", ["can"])
    acl = acl_config(roles, "handle")
    policy = {p["id"]: set(p["rules"]) for p in acl["policies"]}
    a = policy["router-room-a-policy"]
    assert {r for r in a if r.startswith("client-glove-")} and {r for r in a if r.startswith("operator-")}
    assert not {r for r in a if r.startswith(("client-can-", "coordinator", "viewer"))}
    assert "client-glove-time-routed" in a and "operator-ask-routed" in a
    assert {r for r in policy["router-room-b-policy"] if not r.startswith("client-can-")} == set()
    assert "router-room-c-policy" not in policy  # a router without a room: its link carries nothing
    subjects = {s["id"]: s for s in acl["subjects"]}
    assert subjects["router-room-a-certs"] == {"id": "router-room-a-certs", "cert_common_names": ["room-a"]}
    with pytest.raises(Exception, match="has no role"):
        roles.set_room("room-a", ["nobody"])


def test_rogue_client_in_room_b_changes_nothing(rooms):
    """cube's valid client certificate, in room B: answers coord/time, forges can's and glove's
    status, sends operator commands; none of it reaches anyone."""
    for forged in ("can", "glove"):
        res = rooms.probe("cube", "hb", "room-b", rogue_for=forged)
        assert _can(res) == set() and res["rogue_calls"] == [], res
    for cmd in (["run", "stop"], ["run", "start"], ["collect"], ["run", "note", "pwned"]):
        out = rooms.as_("cube", "hb", "room-b", *cmd)
        assert out.returncode == 1 and "the certificate 'cube' is not allowed" in out.stderr, out.stderr
    _untouched(rooms)


def test_revoked_operator_is_refused_after_a_reload_while_the_run_goes_on(rooms):
    out = rooms.as_("bob", "hb", "room-b", "run", "note", "bob was here")
    assert out.returncode == 0, out.stderr
    rooms.drop_name("bob")
    router = rooms.routers["room-b"]
    ready_before = router.log().count("router ready")
    t0 = time.monotonic()
    os.kill(router.pid, signal.SIGHUP)
    rooms.wait(lambda: router.log().count("router ready") > ready_before, 30, "room B's router to reopen")
    reopened = time.monotonic() - t0

    def refused() -> bool:  # not "cannot reach": the router is back and refuses bob
        out = rooms.as_("bob", "hb", "room-b", "run", "note", "revoked")
        return out.returncode == 1 and "the certificate 'bob' is not allowed" in out.stderr
    rooms.wait(refused, 30, "bob refused by room B's reopened router", poll=0.2)
    refused_after = time.monotonic() - t0
    count = _count(rooms, "can")
    rooms.wait(lambda: _count(rooms, "can") > count, 30, "fresh status of can through the reopened router")
    print(f"room router reopened {reopened * 1e3:.0f} ms after SIGHUP, bob refused after {refused_after:.1f} s, "
          f"can's status through it again after {time.monotonic() - t0:.1f} s")
    _untouched(rooms)


def test_revoked_operator_is_refused_by_the_coordinators_router_after_a_reload(rooms):
    """carol connects to the coordinator directly: roles.toml edited, SIGHUP to the server."""
    out = rooms.as_("carol", "coord", "coord", "run", "note", "carol was here")
    assert out.returncode == 0, out.stderr
    rooms.drop_name("carol")
    counts = {cid: _count(rooms, cid) for cid in CLIENTS}
    t0 = time.monotonic()
    os.kill(rooms.server.pid, signal.SIGHUP)
    rooms.server.wait_log("access control reloaded", timeout=30)
    out = rooms.as_("carol", "coord", "coord", "run", "note", "revoked")
    assert out.returncode == 1 and "the certificate 'carol' is not allowed" in out.stderr, out.stderr
    for cid in CLIENTS:  # both rooms' links came back to the re-opened router, with their clients' declarations
        rooms.wait(lambda: _count(rooms, cid) > counts[cid] and rooms.status()["clients"][cid]["alive"], 30,
                   f"fresh status and presence of {cid}")
    line = next(x for x in rooms.server.log().splitlines() if "access control reloaded" in x)
    print(f"{line}; both rooms' statuses through it again after {time.monotonic() - t0:.1f} s")
    _untouched(rooms)


def _count(rooms: SecureRooms, cid: str) -> int:
    st = rooms.status()["clients"][cid].get("status") or {}
    counts = (st.get("run") or {}).get("counts") or {}
    return min((v["count"] for v in counts.values()), default=0)


def test_the_run_across_both_rooms_completes_whole_and_the_audit_holds_it(rooms):
    """Last (it stops the run): the files of both rooms are whole, on the coordinator's time; the
    audit log names each command with its identity and the sessions the router admitted."""
    out = rooms.operator("run", "stop", "--at", "+0.5s")
    assert out.returncode == 0 and out.stdout.count("closed clean") == len(CLIENTS), out.stdout + out.stderr
    out = rooms.operator("collect")
    assert out.returncode == 0 and f"{2 * len(CLIENTS)} copied;" in out.stdout, out.stdout + out.stderr
    run_meta = rooms.manifest()["runs"][0]
    start, stop = run_meta["scheduled_start_ns"], run_meta["scheduled_stop_ns"]
    run = load_session(rooms.server_dir / SESSION)[1]
    for cid in CLIENTS:
        rec = run[cid]
        assert rec.footer.closed == "clean" and rec.footer.dropped == 0
        offsets = [r for r in rec.clock if r.kind == "offset"]
        assert offsets and not any(r.fields.get("flag") for r in offsets)
        # the namespaces share one clock: the true offset is 0, and every bound (through the hop) holds it
        assert all(abs(r.offset_ns) <= r.error_ns for r in offsets), [(r.offset_ns, r.error_ns) for r in offsets]
        err = np.array([r.error_ns for r in offsets]) / 1e6
        print(f"{cid} through {CLIENTS[cid][1]}: {len(offsets)} offsets, bound median {np.median(err):.2f} ms, "
              f"max {err.max():.2f} ms, largest |offset| {max(abs(r.offset_ns) for r in offsets) / 1e6:.2f} ms")
        for name, s in rec.streams.items():
            assert np.all(np.diff(s.seq) == 1), f"{cid} {name}: gap"
            assert start - 10_000_000 <= int(s.t_ns[0]) < start + PERIOD_NS + SLACK_NS, f"{cid} {name} first"
            assert stop - PERIOD_NS - SLACK_NS < int(s.t_ns[-1]) < stop + 5_000_000, f"{cid} {name} last"
        assert load(run.alternates[cid]).footer.closed == "clean"

    assert rooms.manifest()["audit"] == "audit.jsonl"
    events = rooms.audit()
    cmds = [(e["op"], e["by"].get("name"), e["reply"]["ok"]) for e in events if e["event"] == "command"]
    assert ("run_start", "alice", True) in cmds and ("run_stop", "alice", True) in cmds
    assert ("collect", "alice", True) in cmds
    assert ("note", "bob", True) in cmds  # before the revocation; after it, bob never reached the coordinator
    assert [c for c in cmds if c[1] == "carol"] == [("note", "carol", True)]  # once: then refused at the router
    assert [e for e in events if e["event"] == "access_reloaded"]
    assert all(by != "cube" for _, by, _ in cmds)  # the rogue's commands never reached the coordinator
    direct = [e for e in events if e["event"] == "command" and e["op"] == "run_stop"]
    assert direct[0]["by"]["certificate"] == "alice"  # a direct session: the certificate the router checked
    links = {e["certificate"] for e in events if e["event"] == "session"}
    assert {"room-a", "room-b", "alice", "screen", "coordinator"} <= links, links
    text = (rooms.server_dir / SESSION / "audit.jsonl").read_text()
    for cred in os.listdir(rooms.creds):
        if cred.endswith(".key"):
            body = open(rooms.pem(cred)).read().splitlines()[1]  # a line of the private key
            assert body not in text, cred
    _check_stop(rooms)


def _check_stop(rooms: SecureRooms) -> None:
    code = rooms.server.terminate()
    assert code == 0, rooms.server.log()[-2000:]
    out = subprocess.run([sys.executable, "-m", "acq_console.main", "audit", str(rooms.server_dir / SESSION)],
                         capture_output=True, text=True, cwd=REPO, timeout=60)
    assert out.returncode == 0 and "command" in out.stdout and '"op":"run_stop"' in out.stdout, out.stderr
