"""The coordinator and operator commands with real processes: a ``handle server``
router on loopback, ``handle client`` processes reading simulated gloves on ptys,
and the operator commands (``handle status``, ``run``, ``collect``)."""

from __future__ import annotations

import hashlib
import json
import os

import pytest

from importers import load
from tests.support.zenoh_router import assert_cut, handle, lab, procs, wait_until  # noqa: F401  (fixtures)

PERIOD_NS = 10_000_000  # 100 Hz
STREAM = "cyberglove/joints"


def _status(lab) -> dict:
    code, out, err = handle("status", "--connect", lab.endpoint, "--json")
    assert code == 0, err
    return json.loads(out)


def _wait_state(lab, cid, state, timeout=15.0):
    wait_until(lambda: (_status(lab)["clients"].get(cid) or {}).get("state") == state, timeout, f"{cid} {state}")


def _manifest(lab, session="s1") -> dict:
    with open(os.path.join(lab.server_dir, session, "session.json")) as f:
        return json.load(f)


def _files(out: str, status: str) -> int:
    """How many per-file lines of 'handle collect' have this status."""
    return sum(1 for line in out.splitlines() if line.split()[2:3] == [status])


def _sha(path) -> str:
    with open(path, "rb") as f:
        return hashlib.sha256(f.read()).hexdigest()


def test_registry_and_status_command(lab):
    lab.start_server()
    lab.start_client("left")
    lab.start_client("right")
    _wait_state(lab, "left", "idle")
    _wait_state(lab, "right", "idle")
    code, out, _ = handle("status", "--connect", lab.endpoint)
    assert code == 0
    assert "session s1" in out and "no run in progress" in out
    assert "left" in out and "right" in out and "cyberglove" in out
    m = _manifest(lab)
    assert set(m["clients"]) == {"left", "right"} and m["clients"]["left"]["device"] == "cyberglove"


def test_two_runs_scheduled_cut_notes_and_manifest(lab):
    lab.start_server()
    for cid in ("left", "right"):
        lab.start_client(cid)
        _wait_state(lab, cid, "idle")
    runs = []
    for name in ("pour", "shake"):
        code, out, err = handle("run", "start", "--connect", lab.endpoint, "--name", name, "--at", "+0.5s")
        assert code == 0, out + err
        assert f"'{name}'" in out and "left" in out and "right" in out
        _wait_state(lab, "left", "recording")
        code, out, _ = handle("run", "note", "--connect", lab.endpoint, f"note for {name}")
        assert code == 0 and "note added to run" in out
        code, out, err = handle("run", "stop", "--connect", lab.endpoint, "--at", "+0.3s")
        assert code == 0, out + err
        assert "closed clean" in out and out.count(" complete ") == 2
        runs.append(_manifest(lab)["runs"][-1])
    m = _manifest(lab)
    assert [r["number"] for r in m["runs"]] == [1, 2] and [r["name"] for r in m["runs"]] == ["pour", "shake"]
    for r in m["runs"]:
        assert r["state"] == "stopped" and r["notes"][0]["text"] == f"note for {r['name']}"
        start, stop = r["scheduled_start_ns"], r["scheduled_stop_ns"]
        firsts, lasts = [], []
        for cid in ("left", "right"):
            c = r["clients"][cid]
            assert c["closed"] == "clean" and c["counts"][STREAM]["count"] > 50
            err = c["clock"]["error_ns"]
            assert 0 < err < 50_000_000 and c["clock"]["delay_ns"] >= 0
            assert abs(c["clock"]["offset_ns"]) <= err  # one host, one clock: the true offset is 0
            for sfx in ("xml", "mcap"):
                s = load(os.path.join(lab.client_dir(cid), "s1", r["dir"], f"{cid}.{sfx}")).streams[STREAM]
                t = s.t_ns
                # the client cuts where its estimate of the coordinator's clock says (as in the test
                # of a client 300 ms ahead): within the estimates' bound of the true instant
                assert_cut(t, start, stop, PERIOD_NS, seq=s.seq, tol_ns=2 * err, what=f"{cid}.{sfx}")
                counts = c["counts"][STREAM]
                assert {k: counts[k] for k in ("count", "first_t_ns", "last_t_ns")} == \
                    {"count": len(t), "first_t_ns": t[0], "last_t_ns": t[-1]}
            assert c["coverage"]["verdict"] == "complete", c["coverage"]
            firsts.append(t[0] + c["clock"]["offset_ns"])
            lasts.append(t[-1] + c["clock"]["offset_ns"])
        assert r["actual_start_ns"] == min(firsts) and r["actual_stop_ns"] == max(lasts)
    code, out, _ = handle("run", "stop", "--connect", lab.endpoint)
    assert code == 1  # nothing to stop
    code, _, err = handle("run", "stop", "--connect", lab.endpoint)
    assert "no run is in progress" in err


def test_collect_verifies_resumes_and_never_overwrites(lab):
    lab.start_server()
    lab.start_client("left")
    _wait_state(lab, "left", "idle")
    assert handle("run", "start", "--connect", lab.endpoint, "--at", "+0.2s")[0] == 0
    assert handle("run", "stop", "--connect", lab.endpoint, "--at", "+0.8s")[0] == 0
    src = os.path.join(lab.client_dir("left"), "s1", "run-001")
    dst = os.path.join(lab.server_dir, "s1", "run-001")
    # an earlier, interrupted transfer of the MCAP file: resumed, not restarted
    os.makedirs(dst, exist_ok=True)
    with open(os.path.join(src, "left.mcap"), "rb") as f:
        head = f.read(1000)
    with open(os.path.join(dst, "left.mcap.part"), "wb") as f:
        f.write(head)
    code, out, err = handle("collect", "--connect", lab.endpoint)
    assert code == 0, out + err
    assert _files(out, "copied") == 2 and out.rstrip().endswith("2 copied; the session's files are in DATA/s1")
    for sfx in ("xml", "mcap"):
        assert _sha(os.path.join(dst, f"left.{sfx}")) == _sha(os.path.join(src, f"left.{sfx}"))
    assert not os.path.exists(os.path.join(dst, "left.mcap.part"))
    assert load(os.path.join(dst, "left.xml")).footer.closed == "clean"
    # again: already there
    code, out, _ = handle("collect", "--connect", lab.endpoint)
    assert code == 0 and _files(out, "present") == 2
    # a different file in the way is never overwritten
    with open(os.path.join(dst, "left.xml"), "ab") as f:
        f.write(b"<!-- edited -->")
    edited = _sha(os.path.join(dst, "left.xml"))
    code, out, _ = handle("collect", "--connect", lab.endpoint)
    assert code == 1 and "different content; not overwritten" in out
    assert _sha(os.path.join(dst, "left.xml")) == edited
    assert _manifest(lab)["collected"]["left"]["ok"] is False


@pytest.mark.parametrize(
    "args, match",
    [
        (["--name", "../../etc"], "path separator"),
        (["--name", ".."], "'..'"),
        (["--name", "a b"], "unsafe characters"),
        (["--name", "x" * 100], "at most 64"),
        (["--client", "../x"], "path separator"),
        (["--client", "ghost"], "not connected: ghost"),
        (["--at", "soon"], "give a delay"),
    ],
)
def test_unsafe_run_requests_rejected_nothing_changed(lab, args, match):
    lab.start_server()
    lab.start_client("left")
    _wait_state(lab, "left", "idle")
    before = _manifest(lab)
    code, out, err = handle("run", "start", "--connect", lab.endpoint, *args)
    assert code == 1 and match in err
    assert _manifest(lab)["runs"] == before["runs"]
    assert not os.path.exists(os.path.join(lab.client_dir("left"), "s1"))
    assert _status(lab)["clients"]["left"]["state"] == "idle"


def test_bad_note_and_no_coordinator_errors(lab, tmp_path):
    lab.start_server()
    code, _, err = handle("run", "note", "--connect", lab.endpoint, "bell\x07")
    assert code == 1 and "control characters" in err
    code, _, err = handle("run", "start", "--connect", lab.endpoint)
    assert code == 1 and "no clients are connected" in err
    code, _, err = handle("status", "--connect", "tcp/127.0.0.1:9", "--timeout", "1")
    assert code == 1 and "cannot reach the coordinator at tcp/127.0.0.1:9" in err


def test_client_started_before_coordinator_with_config_file(lab, tmp_path):
    from replay.simulators import open_simulator

    sim = lab.sims["cfg"] = open_simulator("cyberglove", rate_hz=100).start()
    (tmp_path / "client.toml").write_text(
        '[client]\nid = "cfg"\ndevice = "cyberglove"\ndata = "cfgdata"\nprobe_period = 1\n'
        f'[device]\nport = "{sim.driver_config["port"]}"\nrate_hz = 50\n'
        f'[zenoh]\nconnect = ["{lab.endpoint}"]\n')
    client = lab.start(["client", "--config", str(tmp_path / "client.toml")], str(tmp_path / "cfg.log"))
    client.wait_log("starting")
    lab.start_server()  # the client keeps retrying until the coordinator is up
    client.wait_log("connected, device", timeout=20)
    _wait_state(lab, "cfg", "idle")
    assert handle("run", "start", "--connect", lab.endpoint, "--at", "+0.2s")[0] == 0
    assert handle("run", "stop", "--connect", lab.endpoint, "--at", "+1s")[0] == 0
    rec = load(tmp_path / "cfgdata" / "s1" / "run-001" / "cfg.xml")
    assert rec.header.config["rate_hz"] == 50
    assert 30 < len(rec.streams[STREAM].t_ns) < 70  # 50 Hz for about a second


def test_collect_during_a_run_skips_the_open_files(lab):
    lab.start_server()
    lab.start_client("left")
    _wait_state(lab, "left", "idle")
    assert handle("run", "start", "--connect", lab.endpoint, "--at", "+0.1s")[0] == 0
    code, out, _ = handle("collect", "--connect", lab.endpoint)
    assert code == 0 and _files(out, "skipped") == 2 and "copied" not in out
    assert not os.path.exists(os.path.join(lab.server_dir, "s1", "run-001", "left.xml"))
    assert handle("run", "stop", "--connect", lab.endpoint, "--at", "+0.1s")[0] == 0
    code, out, _ = handle("collect", "--connect", lab.endpoint)
    assert code == 0 and _files(out, "copied") == 2


def test_clients_with_different_clocks_cut_the_same_instant(lab):
    lab.start_server()
    lab.start_client("left")
    lab.start_client("ahead", "--simulate-clock-offset-ms", "300")  # its clock is 300 ms ahead
    _wait_state(lab, "left", "idle")
    _wait_state(lab, "ahead", "idle")
    wait_until(lambda: ((_status(lab)["clients"]["ahead"]["status"] or {}).get("clock") or {}).get("offset_ns"),
               10, "an offset estimate")
    assert handle("run", "start", "--connect", lab.endpoint, "--at", "+0.3s")[0] == 0
    code, out, err = handle("run", "stop", "--connect", lab.endpoint, "--at", "+1s")
    assert code == 0, out + err
    run = _manifest(lab)["runs"][0]
    start, stop = run["scheduled_start_ns"], run["scheduled_stop_ns"]
    for cid in ("left", "ahead"):
        clock = run["clients"][cid]["clock"]
        off, err = clock["offset_ns"], clock["error_ns"]  # coordinator minus client, and its bound
        assert abs(off - (-300_000_000 if cid == "ahead" else 0)) <= err
        s = load(os.path.join(lab.client_dir(cid), "s1", "run-001", f"{cid}.mcap")).streams[STREAM]
        assert_cut(s.t_ns + off, start, stop, PERIOD_NS, seq=s.seq, tol_ns=2 * err, what=cid)


def test_room_router_refuses_to_start_without_a_router_to_peer_with(capsys, monkeypatch):
    from acq_console.main import main

    monkeypatch.delenv("HANDLE_CONNECT", raising=False)
    assert main(["router", "--listen", "tcp/127.0.0.1:0"]) == 1
    assert "a room router needs --connect" in capsys.readouterr().err


def test_run_start_reports_a_client_that_never_answers_within_its_deadline(lab):
    """A client that takes the prepare and never answers (its process stopped with SIGSTOP:
    a machine starved of CPU) is reported by name, within the command's deadline (5 s for
    the prepare), and the other client still starts; the run start does not wait for it."""
    import signal
    import time

    lab.start_server()
    lab.start_client("fine")
    frozen = lab.start_client("frozen")
    _wait_state(lab, "fine", "idle")
    _wait_state(lab, "frozen", "idle")
    os.kill(frozen.pid, signal.SIGSTOP)
    try:
        t0 = time.monotonic()
        code, out, err = handle("run", "start", "--connect", lab.endpoint, "--at", "+0.5s", "--timeout", "60")
        took = time.monotonic() - t0
    finally:
        os.kill(frozen.pid, signal.SIGCONT)
    assert code == 1, out + err
    lines = {line.split()[0]: line for line in out.splitlines()[1:] if line.strip()}
    assert "ok" in lines["fine"].split() and "starts at" in lines["fine"], out
    assert "FAILED" in lines["frozen"] and "no reply to 'prepare'" in lines["frozen"], out
    assert "1 client(s) failed" in err
    assert took < 15.0, f"run start took {took:.1f} s"  # prepare 5 s (+1 s grace), start, and the command's own start-up
    run = _manifest(lab)["runs"][0]
    assert run["clients"]["frozen"]["prepared"] is False and run["clients"]["fine"]["started"] is True
    # woken, it takes the late prepare, then the abort the coordinator sent after it: no file is left open
    wait_until(lambda: ((_status(lab)["clients"]["frozen"].get("status") or {}).get("last_run") or {}).get("run") == 1,
               20, "the late prepare closed")
    st = _status(lab)["clients"]["frozen"]["status"]
    assert st["state"] == "idle" and st["last_run"]["closed"] == "aborted", st
    assert "not answered in time" in st["last_run"]["reason"]
    _wait_state(lab, "fine", "recording")  # the abort was for the frozen one only
