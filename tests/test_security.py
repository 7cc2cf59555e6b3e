"""Who may do what on the lab network, checked against a real router with the lab's access control.

One router (password logins, roles.toml) and one real glove client recording a run serve the
role checks: for each role, and for a session without credentials, what it may do and what
is refused, with the error the refusal gives. Then the attacks of issue 13: a rogue time
responder, a forged time reference mid-run, a hostile coordinator reply, an oversized file
offered to collect, and an unprotected server on a non-loopback address.
"""

from __future__ import annotations

import json
import os
import re
import subprocess
import sys
import threading
import time

import pytest

from acq_clients.client import AcqClient
from acq_clients.client_options import ClientOptions
from acq_clients.devices import driver_class
from acq_common import messages
from acq_common.errors import ConfigError
from acq_common.zenoh_config import ZenohSettings, open_session
from acq_server.coordinator import Coordinator
from acq_server.credentials import add_user, init_lab, issue
from importers import load
from importers.align import fit_clock
from replay.simulators import open_simulator
from tests.support.zenoh_router import REPO, assert_cut, endpoint, handle, procs, wait_until  # noqa: F401 (fixture)

STREAM = "cyberglove/joints"
PERIOD_NS = 10_000_000
# A refused declaration or publication is dropped silently by Zenoh: there is no event to wait
# for, only time in which it would have arrived (a round trip here is well under a millisecond).
SILENCE_S = 0.5


class _Client:
    """An in-process acquisition client on a simulated glove, with its own login."""

    def __init__(self, cid: str, folder: str, settings: ZenohSettings, **opts) -> None:
        self.sim = open_simulator("cyberglove", rate_hz=100).start()
        dev = driver_class("cyberglove")(**self.sim.driver_config)
        self.client = AcqClient(dev, ClientOptions(cid, folder, settings, probe_period_s=0.5, **opts))
        self.stop = threading.Event()
        self.thread = threading.Thread(target=self.client.serve, args=(self.stop,), name=f"serve-{cid}")
        self.thread.start()

    def close(self) -> None:
        self.stop.set()
        self.thread.join(timeout=15)
        self.sim.stop()


class SecureLab:
    def __init__(self, folder) -> None:
        self.dir = folder
        self.creds = str(folder / "creds")
        init_lab(self.creds)
        for name, role in (("glove", "client"), ("cube", "client"), ("alice", "operator"), ("screen", "viewer")):
            add_user(self.creds, name, role)
        with open(os.path.join(self.creds, "users.txt"), "a") as f:
            f.write("stranger:no-role-given\n")  # a valid login that roles.toml does not name
        self.ep = endpoint()
        self.settings = ZenohSettings(listen=[self.ep], dictionary_file=os.path.join(self.creds, "users.txt"),
                                      roles_file=os.path.join(self.creds, "roles.toml"))
        self.coord = Coordinator(str(folder / "server"), self.settings, session="sec").open()
        self.glove = _Client("glove", str(folder / "glove"), self.login("glove"))

    def password(self, user: str) -> str:
        if user == "stranger":
            return "no-role-given"
        with open(os.path.join(self.creds, f"{user}.pw")) as f:
            return f.read().strip()

    def login(self, user: str | None) -> ZenohSettings:
        if user is None:
            return ZenohSettings(connect=[self.ep])
        return ZenohSettings(connect=[self.ep], user=user, password=self.password(user))

    def open(self, user: str | None):
        return open_session(self.login(user).client_config(wait=False), f"session of {user}", [self.ep])

    def cli(self, user: str | None, *args: str) -> tuple[int, str, str]:
        extra = []
        if user is not None:
            extra = ["--user", user, "--password-file",
                     os.path.join(self.creds, f"{user}.pw") if user != "stranger" else self._stranger_pw()]
        return handle(*args, "--connect", self.ep, "--timeout", "5", *extra)

    def _stranger_pw(self) -> str:
        path = os.path.join(self.creds, "stranger.pw")
        with open(path, "w") as f:
            f.write("no-role-given\n")
        return path

    def close(self) -> None:
        self.glove.close()
        self.coord.close()


@pytest.fixture(scope="module")
def lab(tmp_path_factory):
    lab = SecureLab(tmp_path_factory.mktemp("secure-lab"))
    try:
        assert lab.coord.wait_for_clients(["glove"], 15), "the glove client did not register with its login"
        res = lab.coord.run_start(name="guarded", at_s=0.2)
        assert res["clients"]["glove"]["ok"], res
        wait_until(lambda: lab.glove.client.state() == messages.RECORDING, 10, "glove recording")
        yield lab
    finally:
        lab.close()


def _recording(lab) -> None:
    assert lab.glove.client.state() == messages.RECORDING and lab.glove.client.recorder is not None
    assert abs(lab.glove.client.estimate.offset_ns) < 50_000_000 and lab.glove.client.clock_jumps == 0


# What each role may do. "cmd": run commands through the coordinator; "status": the coordinator's
# status; "live": receive the clients' live data. Nobody but the coordinator may reach a client.
ALLOWED = {
    "alice": {"status", "cmd", "live", "explore", "presence"},   # operator
    "screen": {"status", "live", "presence"},                    # viewer
    "cube": set(),                        # another device client: only its own keys
    "stranger": set(),                    # a valid login without a role
}


@pytest.mark.parametrize("user", list(ALLOWED))
def test_role_allows_and_refuses(lab, user):
    allowed = ALLOWED[user]
    z = lab.open(user)
    rogue_calls: list[str] = []

    def rogue(query):
        rogue_calls.append(str(query.key_expr))
        query.reply(query.key_expr, messages.encode({"ok": True, "t2": time.time_ns() + 5 * 10**9,
                                              "t3": time.time_ns() + 5 * 10**9, "id": "glove"}))
    try:
        keys = lab.coord.keys
        # status (coord/status) and run commands (coord/cmd)
        if "status" in allowed:
            assert messages.call(z, keys.coord_status, "status")["session"] == "sec"
        else:
            with pytest.raises(messages.RefusedError, match="access control"):
                messages.call(z, keys.coord_status, "status")
        runs_before = len(lab.coord.session.runs)
        if "cmd" in allowed:
            assert messages.call(z, keys.coord_cmd, "note", text=f"from {user}")["session"] == "sec"
        else:
            with pytest.raises(messages.RefusedError, match="access control"):
                messages.call(z, keys.coord_cmd, "run_stop", at_s=0.1)
            with pytest.raises(messages.RefusedError, match="access control"):
                messages.call(z, keys.coord_cmd, "run_start", name="forged", at_s=0.1)
            assert len(lab.coord.session.runs) == runs_before
        # nobody but the coordinator reaches a client: abort, and reading its files
        with pytest.raises(messages.RefusedError, match="access control"):
            messages.call(z, keys.client_cmd("glove"), "abort", reason="pwned")
        with pytest.raises(messages.RefusedError, match="access control"):
            messages.call(z, keys.client_files("glove"), "list", session="sec")
        with pytest.raises(messages.RefusedError, match="access control"):
            messages.call(z, keys.client_files("glove"), "read", session="sec", path="run-001/glove.mcap", offset=0, size=100)
        # declaring coord/time and another client's keys: dropped by the router
        ents = [z.declare_queryable(keys.time, rogue), z.declare_queryable(keys.coord_cmd, rogue),
                z.declare_queryable(keys.client_cmd("glove"), rogue), z.liveliness().declare_token(keys.client("ghost")),
                z.declare_queryable(keys.client_files("glove"), rogue)]
        forged = z.declare_publisher(keys.client_status("glove"))
        forged.put(messages.encode({"id": "glove", "state": "error", "error": "pwned"}))
        probes_before = lab.glove.client.estimate.t_ns
        wait_until(lambda: lab.glove.client.estimate.t_ns > probes_before, 5, "a fresh glove time probe")
        assert messages.call(lab.coord.z, keys.client_cmd("glove"), "ping")["id"] == "glove"
        assert lab.coord.call("glove", "state")["status"]["state"] == messages.RECORDING
        time.sleep(SILENCE_S)
        assert rogue_calls == [], f"{user}'s queryables were asked: {rogue_calls}"
        assert "ghost" not in lab.coord.registry.alive()
        assert lab.coord.registry.get("glove").status.get("error") != "pwned"
        # live data
        sub = z.declare_subscriber(keys.live_any(), __import__("zenoh").handlers.RingChannel(64))
        if "live" in allowed:
            sample = sub.recv()  # the glove publishes at 10 Hz during the run
            assert str(sample.key_expr).startswith("handle/clients/glove/live/")
        else:
            time.sleep(SILENCE_S)
            assert sub.try_recv() is None, f"{user} received live data"
        sub.undeclare()
        # who is connected: the clients' liveliness tokens (the console shows them)
        seen: list[str] = []  # (its own "ghost" token it sees locally, as every session does)
        tokens = z.liveliness().declare_subscriber(
            keys.clients_any, lambda s: seen.append(str(s.key_expr)) if "ghost" not in str(s.key_expr) else None,
            history=True)
        if "presence" in allowed:
            wait_until(lambda: keys.client("glove") in seen, 5, f"{user} to see glove's token")
        else:
            time.sleep(SILENCE_S)
            assert seen == [], f"{user} saw {seen}"
        tokens.undeclare()
        # publishing exploration results (handle explore live), seen by a viewer
        with lab.open("screen") as viewer:
            got = viewer.declare_subscriber(f"{keys.prefix}/explore/**", __import__("zenoh").handlers.RingChannel(8))
            pub = z.declare_publisher(keys.explore("target"))
            if "explore" in allowed:
                wait_until(lambda: (pub.put(b"{}"), got.try_recv())[1] is not None, 5, "the viewer to receive it")
            else:
                pub.put(b"{}")
                time.sleep(SILENCE_S)
                assert got.try_recv() is None, f"{user} published exploration results"
            pub.undeclare()
            got.undeclare()
        for e in [*ents, forged]:
            e.undeclare()
        _recording(lab)  # the run went on untouched, on the coordinator's time
    finally:
        z.close()


def test_role_refusals_read_clearly_on_the_command_line(lab):
    code, out, err = lab.cli("screen", "status")
    assert code == 0 and "glove" in out and "recording" in out, err
    code, _, err = lab.cli("screen", "run", "stop")
    assert code == 1 and "refused 'run_stop': the login 'screen' is not allowed to do that" in err, err
    code, _, err = lab.cli("cube", "collect")
    assert code == 1 and "refused 'collect': the login 'cube' is not allowed" in err, err
    code, _, err = lab.cli("stranger", "status")
    assert code == 1 and "refused 'status': the login 'stranger'" in err and "roles.toml" in err, err
    code, _, err = lab.cli(None, "status")  # no credentials at all: the login itself is refused
    assert code == 1 and "is up but refused this session: the credentials were not accepted" in err, err
    with pytest.raises(ConfigError, match="credentials were not accepted"):
        lab.open(None)
    _recording(lab)


def test_status_carries_no_server_path(lab):
    code, out, err = lab.cli("alice", "status", "--json")
    assert code == 0, err
    st = json.loads(out)
    assert st["session"] == "sec" and str(lab.dir) not in out and "data_dir" not in st


def test_operator_runs_and_collects_the_coordinator_alone_reads_files(lab):
    """Last of the role checks (it stops the guarded run): an operator's run stop and collect
    work through the coordinator; the files reach the coordinator only."""
    code, out, err = lab.cli("alice", "run", "stop", "--at", "+0.2s")
    assert code == 0 and "closed clean" in out and "jump" not in out, out + err
    code, out, err = lab.cli("alice", "collect")
    assert code == 0 and "run-001/glove.mcap" in out and "copied" in out, out + err
    rec = load(lab.dir / "server" / "sec" / "run-001" / "glove.mcap")
    offsets = [c for c in rec.clock if c.kind == "offset"]
    assert offsets and all(abs(c.offset_ns) < 50_000_000 and "flag" not in c.fields for c in offsets)


# -- a client whose credential is not its id ---------------------------------------------------
def test_client_with_another_clients_credential_is_not_seen_and_says_why(lab, caplog):
    c = _Client("cube", str(lab.dir / "impostor"), lab.login("glove"))  # glove's login, cube's id
    try:
        wait_until(lambda: "does not see client 'cube'" in caplog.text, 20, "the client to explain")
        assert "cube" not in lab.coord.registry.alive()
        assert "role client in roles.toml" in caplog.text
    finally:
        c.close()


# -- mutual TLS: the certificate's common name is the identity ------------------------------------
def test_mutual_tls_certificates_carry_the_roles(tmp_path):
    creds = str(tmp_path / "creds")
    init_lab(creds)
    issue(creds, "coordinator", "coordinator", hosts=["127.0.0.1"])
    for name, role in (("glove", "client"), ("alice", "operator"), ("screen", "viewer")):
        issue(creds, name, role)

    def pem(n):
        return os.path.join(creds, n)

    ep = endpoint(proto="tls")
    settings = ZenohSettings(listen=[ep], tls_certificate=pem("coordinator.pem"), tls_private_key=pem("coordinator.key"),
                             tls_root_ca=pem("ca.pem"), tls_mtls=True, roles_file=pem("roles.toml"))
    with Coordinator(str(tmp_path / "server"), settings, session="m1") as coord:
        glove = _Client("glove", str(tmp_path / "glove"), ZenohSettings(
            connect=[ep], tls_root_ca=pem("ca.pem"), tls_certificate=pem("glove.pem"),
            tls_private_key=pem("glove.key"), tls_mtls=True))
        try:
            assert coord.wait_for_clients(["glove"], 15)

            def cli(name, *args):
                return handle(*args, "--connect", ep, "--timeout", "5", "--tls-ca", pem("ca.pem"), "--mtls",
                              "--tls-cert", pem(f"{name}.pem"), "--tls-key", pem(f"{name}.key"))
            code, out, err = cli("alice", "run", "start", "--at", "+0.1s")
            assert code == 0 and "running" in out, err
            code, _, err = cli("screen", "run", "stop")
            assert code == 1 and "refused 'run_stop': the certificate 'screen' is not allowed" in err, err
            code, _, err = cli("glove", "status")
            assert code == 1 and "refused 'status': the certificate 'glove'" in err, err
            code, out, err = cli("screen", "status")
            assert code == 0 and "glove" in out, err
            code, out, err = cli("alice", "run", "stop", "--at", "+0.1s")
            assert code == 0 and "closed clean" in out, out + err
            code, _, err = handle("status", "--connect", ep, "--timeout", "3", "--tls-ca", pem("ca.pem"))
            assert code == 1 and "credentials were not accepted" in err, err  # no certificate
        finally:
            glove.close()


# -- the time reference ----------------------------------------------------------------------
def test_forged_time_reference_mid_run_is_flagged_not_applied(tmp_path):
    """The time service starts answering 5 s ahead during a run (a rogue took its place, or
    the coordinator's clock stepped): the client refuses the jump, writes it flagged into the
    files and reports it; the run still starts and stops at the coordinator's instants."""
    ep = endpoint()
    with Coordinator(str(tmp_path / "server"), ZenohSettings(listen=[ep]), session="t1") as coord:
        glove = _Client("glove", str(tmp_path / "glove"), ZenohSettings(connect=[ep]))
        try:
            assert coord.wait_for_clients(["glove"], 15)
            wait_until(lambda: glove.client.estimate is not None, 10, "a first offset estimate")
            res = coord.run_start(at_s=0.2)
            wait_until(lambda: glove.client.state() == messages.RECORDING, 10, "recording")
            coord._entities[0].undeclare()  # the genuine time service goes away ...

            def forged(query):  # ... and something answers 5 s ahead
                t = time.time_ns() + 5 * 10**9
                query.reply(query.key_expr, messages.encode({"ok": True, "t2": t, "t3": t}))
            fake = coord.z.declare_queryable(coord.keys.time, forged)
            wait_until(lambda: glove.client.clock_jumps >= 2, 10, "the jump to be noticed")
            status = coord.call("glove", "state")["status"]
            jumped = re.search(r"jumped by \+(\d+\.\d) ms during the run \(bound 50 ms\): not applied",
                               status["clock"]["warning"])
            assert jumped and abs(float(jumped.group(1)) - 5000) < 100, status["clock"]["warning"]
            assert abs(glove.client.estimate.offset_ns) < 50_000_000  # still the genuine offset
            stop = coord.run_stop(at_s=0.3)
            fake.undeclare()
        finally:
            glove.close()
    entry = stop["clients"]["glove"]
    assert entry["closed"] == "clean" and entry["clock"]["jumps"] >= 2
    for sfx in ("xml", "mcap"):
        rec = load(tmp_path / "glove" / "t1" / "run-001" / f"glove.{sfx}")
        assert_cut(rec.streams[STREAM].t_ns, res["at_ns"], stop["at_ns"], PERIOD_NS,
                   seq=rec.streams[STREAM].seq, tol_ns=50_000_000, what=sfx)
        flagged = [c for c in rec.clock if c.kind == "offset" and c.fields.get("flag") == "offset_jump"]
        assert len(flagged) >= 2 and all(c.fields["applied"] is False for c in flagged), sfx
        assert all(abs(c.fields["jump_ns"] - 5 * 10**9) < 100_000_000 for c in flagged)
        assert abs(fit_clock(rec.clock).offset_ns) < 50_000_000  # the importers' fit leaves them out


# -- a hostile coordinator reply ---------------------------------------------------------------
HOSTILE = [
    {"ok": True, "session": 5, "runs": 1, "clients": {}, "run": None},
    {"ok": True, "session": "s", "runs": 1, "clients": {"x": 3}, "run": None},
    {"ok": True, "session": "s", "runs": 1, "clients": {"x": {"state": "idle", "status": {"clock": 7}}}, "run": None},
    {"ok": True, "session": "s", "runs": 1, "clients": [], "run": [1]},
    {"ok": False},
]


def test_hostile_coordinator_reply_is_a_clear_error(tmp_path):
    import zenoh

    ep = endpoint()
    replies = iter(HOSTILE * 2)
    with zenoh.open(ZenohSettings(listen=[ep]).router_config()) as fake:
        def answer(query):
            query.reply(query.key_expr, messages.encode(next(replies), limit=messages.MAX_REPLY_BYTES))
        qs = [fake.declare_queryable(k, answer) for k in (messages.Keys().coord_status, messages.Keys().coord_cmd)]
        for _ in HOSTILE:
            code, out, err = handle("status", "--connect", ep, "--timeout", "3")
            assert code == 1 and "error:" in err and "Traceback" not in err + out, err
            assert "reply" in err and ("malformed" in err or "bad" in err or "not a success" in err), err
        code, out, err = handle("run", "stop", "--connect", ep, "--timeout", "3")
        assert code == 1 and "Traceback" not in err and "run stop" in err, err
        for q in qs:
            q.undeclare()


# -- collect from a client that lies about its files ---------------------------------------------
def test_oversized_collect_file_is_refused_and_nothing_kept(lab_for_collect):
    coord, folder, rogue_calls = lab_for_collect
    res = coord.collect()["clients"]
    glove = {f["path"]: f for f in res["glove"]["files"]}
    assert glove["run-001/glove.mcap"]["status"] == "copied"  # the honest client's files are unaffected
    cube = {f["path"]: f for f in res["cube"]["files"]}
    grows = cube["run-001/cube.mcap"]
    assert grows["status"] == "error" and "refused, nothing kept" in grows["error"]
    assert "serves a file of 20000000 bytes, its own list says 1000" in grows["error"]
    big = cube["run-001/cube.xml"]
    assert big["status"] == "error" and "more than the limit" in big["error"]
    sess = folder / "server" / "c1"
    assert sorted(p.name for p in (sess / "run-001").iterdir()) == ["glove.mcap", "glove.xml"]  # no cube file, no .part
    assert rogue_calls["read"] == 1  # one chunk asked, then refused: never 20 MB


@pytest.fixture
def lab_for_collect(tmp_path):
    import zenoh

    ep = endpoint()
    with Coordinator(str(tmp_path / "server"), ZenohSettings(listen=[ep]), session="c1") as coord:
        glove = _Client("glove", str(tmp_path / "glove"), ZenohSettings(connect=[ep]))
        calls = {"read": 0}
        with zenoh.open(ZenohSettings(connect=[ep]).client_config(wait=False)) as z:
            def files(query):
                msg = json.loads(query.payload.to_bytes())
                if msg["op"] == "list":
                    query.reply(query.key_expr, messages.ok(files=[
                        {"path": "run-001/cube.mcap", "size": 1000, "complete": True, "sha256": "0" * 64},
                        {"path": "run-001/cube.xml", "size": 100 * 1024**3, "complete": True, "sha256": "0" * 64}]))
                    return
                calls["read"] += 1  # claims a 20 MB file and sends what was asked
                query.reply(query.key_expr, b"x" * msg["size"], attachment=messages.encode(
                    {"offset": msg["offset"], "n": msg["size"], "size": 20_000_000}))
            tok = z.liveliness().declare_token(coord.keys.client("cube"))
            q = z.declare_queryable(coord.keys.client_files("cube"), files)
            try:
                assert coord.wait_for_clients(["glove", "cube"], 15, with_status=False)
                coord.wait_for_clients(["glove"], 15)
                coord.run_start(at_s=0.1, clients=["glove"])
                wait_until(lambda: glove.client.state() == messages.RECORDING, 10, "recording")
                coord.run_stop(at_s=0.1)
                yield coord, tmp_path, calls
            finally:
                q.undeclare()
                tok.undeclare()
                glove.close()


# -- an unprotected server is not reachable beyond loopback ------------------------------------
@pytest.mark.netns
def test_server_without_credentials_is_not_reachable_from_the_network(tmp_path, procs):
    """In a namespace of its own the server listens at its default (port 7447): another host
    of the lab network cannot reach it; listening on all interfaces is refused without the
    explicit option, and works (with a warning) with it."""
    from tests.support.netns import LabNetwork, netns_missing_reason

    reason = netns_missing_reason()
    if reason:
        pytest.skip(reason)
    with LabNetwork(["coord", "op"], subnet="10.231.113") as net:
        remote = f"tcp/{net.addr['coord']}:{messages.DEFAULT_PORT}"

        def status_from_op():
            return net.run("op", [sys.executable, "-m", "acq_console.main", "status", "--connect", remote,
                                  "--timeout", "3"], capture_output=True, text=True, cwd=REPO, timeout=60)

        def local_status():
            return net.run("coord", [sys.executable, "-m", "acq_console.main", "status", "--timeout", "3"],
                           capture_output=True, text=True, cwd=REPO, timeout=60)
        server = procs(["server", "--data", str(tmp_path / "d1"), "--session", "n1"], str(tmp_path / "s1.log"),
                       wrap=net.cmd("coord", []))
        server.wait_log("coordinator ready")
        assert f"listening on {messages.DEFAULT_LISTEN}" in server.log()
        assert local_status().returncode == 0  # the operator on the server's own computer reaches it
        out = status_from_op()
        assert out.returncode == 1 and "nothing accepted the connection" in out.stderr, out.stderr
        server.terminate()

        refused = net.run("coord", [sys.executable, "-m", "acq_console.main", "server", "--listen",
                                    f"tcp/0.0.0.0:{messages.DEFAULT_PORT}", "--data", str(tmp_path / "d2")],
                          capture_output=True, text=True, cwd=REPO, timeout=60)
        assert refused.returncode == 1 and "refusing to listen on tcp/0.0.0.0:7447 without authentication" in refused.stderr
        assert "--insecure-open-network" in refused.stderr
        assert not (tmp_path / "d2").exists()  # refused before anything was created

        server = procs(["server", "--listen", f"tcp/0.0.0.0:{messages.DEFAULT_PORT}", "--insecure-open-network",
                        "--data", str(tmp_path / "d3"), "--session", "n3"], str(tmp_path / "s3.log"),
                       wrap=net.cmd("coord", []))
        server.wait_log("coordinator ready")
        assert "WARNING: INSECURE: listening on tcp/0.0.0.0:7447 without authentication" in server.log()
        out = status_from_op()
        assert out.returncode == 0 and "session n3" in out.stdout, out.stderr


def test_server_refuses_an_open_address_without_the_option(tmp_path):
    ep = endpoint().replace("127.0.0.1", "0.0.0.0")
    out = subprocess.run([sys.executable, "-m", "acq_console.main", "server", "--listen", ep,
                          "--data", str(tmp_path / "d")], capture_output=True, text=True, cwd=REPO, timeout=60)
    assert out.returncode == 1 and "refusing to listen on" in out.stderr and "--insecure-open-network" in out.stderr
    users = tmp_path / "users.txt"
    users.write_text("alice:pw\n")
    out = subprocess.run([sys.executable, "-m", "acq_console.main", "server", "--listen", ep, "--dictionary", str(users),
                          "--data", str(tmp_path / "d")], capture_output=True, text=True, cwd=REPO, timeout=60)
    assert out.returncode == 1 and "without a roles file (--roles)" in out.stderr, out.stderr


def test_client_with_a_wrong_password_says_the_credentials_were_refused(lab, caplog):
    bad = ZenohSettings(connect=[lab.ep], user="glove", password="not-its-password")
    c = _Client("glove2", str(lab.dir / "badpw"), bad)
    try:
        wait_until(lambda: "credentials were not accepted" in caplog.text, 15, "the client to explain")
        assert "glove2" not in lab.coord.registry.alive()
    finally:
        c.close()


# -- handle certs ------------------------------------------------------------------------------
def test_certs_commands_make_the_lab_credentials(tmp_path):
    d = str(tmp_path / "lab")
    code, out, err = handle("certs", "init", d)
    assert code == 0 and "lab CA made" in out, err
    code, out, err = handle("certs", "server", d, "--host", "lab-server", "--host", "10.0.0.5")
    assert code == 0 and "coordinator certificate issued for lab-server, 10.0.0.5" in out, err
    code, out, err = handle("certs", "issue", d, "glove", "--role", "client")
    assert code == 0 and "client certificate for glove" in out, err
    code, out, err = handle("certs", "user", d, "wall", "--role", "viewer")
    assert code == 0 and "viewer login wall" in out, err
    code, out, err = handle("certs", "list", d)
    assert code == 0 and "coordinator  coordinator" in out and "client       glove" in out and "viewer       wall" in out
    for secret in ("ca.key", "coordinator.key", "glove.key", "users.txt", "wall.pw"):
        assert os.stat(os.path.join(d, secret)).st_mode & 0o077 == 0, secret  # private to its owner
    code, _, err = handle("certs", "issue", d, "glove", "--role", "operator")
    assert code == 1 and "'glove' is already a client; a name has one role" in err
    code, _, err = handle("certs", "user", d, "glove", "--role", "client")  # same name and role: a password too
    assert code == 0, err
    code, _, err = handle("certs", "issue", d, "glove", "--role", "client")
    assert code == 1 and "already exist" in err and "not overwritten" in err

    from cryptography import x509
    from cryptography.x509.oid import ExtendedKeyUsageOID, NameOID

    cert = x509.load_pem_x509_certificate(open(os.path.join(d, "coordinator.pem"), "rb").read())
    assert cert.subject.get_attributes_for_oid(NameOID.COMMON_NAME)[0].value == "coordinator"
    san = cert.extensions.get_extension_for_class(x509.SubjectAlternativeName).value
    assert {"lab-server", "localhost"} <= set(san.get_values_for_type(x509.DNSName))
    eku = cert.extensions.get_extension_for_class(x509.ExtendedKeyUsage).value
    assert ExtendedKeyUsageOID.CLIENT_AUTH in eku and ExtendedKeyUsageOID.SERVER_AUTH in eku


def test_roles_file_from_the_config_is_relative_to_it(tmp_path):
    from acq_common.zenoh_config import exposure

    s = ZenohSettings.from_table({"listen": ["tls/0.0.0.0:7447"], "tls": {"mtls": True},
                                  "auth": {"roles": "certs/roles.toml"}}, str(tmp_path))
    assert s.roles_file == str(tmp_path / "certs" / "roles.toml")
    assert exposure(s) is None  # authenticated, with roles: no warning, no refusal
    with pytest.raises(ConfigError, match="a roles file needs authentication"):
        exposure(ZenohSettings(roles_file=s.roles_file))
    assert exposure(ZenohSettings(listen=["tcp/[::1]:7447", "tcp/localhost:7448"])) is None  # loopback


def test_room_router_refuses_an_open_address_and_roles(tmp_path):
    ep = endpoint().replace("127.0.0.1", "0.0.0.0")
    base = [sys.executable, "-m", "acq_console.main", "router", "--listen", ep, "--connect", endpoint()]
    out = subprocess.run(base, capture_output=True, text=True, cwd=REPO, timeout=60)
    assert out.returncode == 1 and "refusing to listen on" in out.stderr and "--insecure-open-network" in out.stderr
    users = tmp_path / "users.txt"
    users.write_text("alice:pw\n")
    (tmp_path / "roles.toml").write_text('[roles]\noperator = ["alice"]\n')
    out = subprocess.run([*base, "--dictionary", str(users), "--roles", str(tmp_path / "roles.toml")],
                         capture_output=True, text=True, cwd=REPO, timeout=60)
    assert out.returncode == 1 and "a room router with --roles needs mutual TLS" in out.stderr, out.stderr
