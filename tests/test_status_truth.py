"""What the operator is told is true (a real router, clients on real ptys, a real small tmpfs):

- a healthy run's status never says incomplete;
- a client says when it lost the coordinator, and blames no roles file for it;
- a coordinator restarted after a run's files closed shows no phantom run, and one restarted
  without --session leaves no empty session folder behind;
- a prepare on a full or nearly full disk is refused with the free space named.
"""

from __future__ import annotations

import json
import os
import time

import pytest

from tests.support.zenoh_router import handle, lab, procs, wait_until  # noqa: F401  (fixtures)

STREAM = "cyberglove/joints"


def _status(lab) -> dict:
    code, out, err = handle("status", "--connect", lab.endpoint, "--json", "--timeout", "5")
    assert code == 0, err
    return json.loads(out)


def _state(lab, cid) -> str:
    return (_status(lab)["clients"].get(cid) or {}).get("state", "")


def _wait_state(lab, cid, state, timeout=20.0):
    wait_until(lambda: _state(lab, cid) == state, timeout, f"{cid} {state}")


@pytest.mark.slow
def test_a_healthy_60_s_run_never_shows_incomplete(lab):
    lab.start_server()
    lab.start_client("left")
    _wait_state(lab, "left", "idle")
    assert handle("run", "start", "--connect", lab.endpoint, "--at", "+0.5s")[0] == 0
    seen, verdicts = [], set()
    t_end = time.monotonic() + 60.0
    while time.monotonic() < t_end:
        c = _status(lab)["clients"]["left"]
        cov = c.get("coverage")
        if cov is not None:
            seen.append((round(60 - (t_end - time.monotonic()), 1), cov))
            verdicts.add(cov["verdict"])
            assert cov["verdict"] == "complete", f"{seen[-1][0]} s into the run: {cov}"
        time.sleep(0.5)  # the operator's refresh, not a wait for an event
    assert len(seen) > 60 and verdicts == {"complete"}
    code, out, _ = handle("run", "stop", "--connect", lab.endpoint, "--at", "+0.2s")
    assert code == 0, out


def test_a_client_says_it_lost_the_coordinator_and_blames_no_roles_file(lab):
    lab.start_server()
    client = lab.start_client("left")
    _wait_state(lab, "left", "idle")
    lab.server.terminate()
    wait_until(lambda: "lost the coordinator" in client.log(), 15, "the client to say it lost the coordinator")
    n = client.log().count("time service")
    time.sleep(3.0)  # three probe periods (--probe-period 1) without a coordinator
    log = client.log()
    assert "roles.toml" not in log and log.count("time service") == n, log[-2000:]
    lab.start_server()
    wait_until(lambda: "coordinator is back" in client.log(), 20, "the client to say the coordinator is back")
    _wait_state(lab, "left", "idle")
    time.sleep(6.0)  # past the 5 s in which a registry that has not seen it yet is no refusal
    assert "roles.toml" not in client.log(), client.log()[-2000:]


def test_a_restarted_coordinator_shows_no_phantom_run(lab):
    lab.start_server()
    client = lab.start_client("left")
    _wait_state(lab, "left", "idle")
    assert handle("run", "start", "--connect", lab.endpoint, "--at", "+0.2s")[0] == 0
    _wait_state(lab, "left", "recording")
    lab.server.kill()  # the coordinator dies mid-run; the client's files then close (it is restarted)
    client.terminate()
    lab.start_server()
    lab.start_client("left")
    _wait_state(lab, "left", "idle")
    st = _status(lab)
    assert st["run"] is None, st["run"]
    code, out, err = handle("run", "start", "--connect", lab.endpoint, "--at", "+0.2s")
    assert code == 0 and "run 2" in out, out + err
    runs = json.load(open(os.path.join(lab.server_dir, "s1", "session.json")))["runs"]
    assert runs[0]["state"] == "stopped" and runs[0]["closed_while_coordinator_down"], runs[0]
    assert "not reported closed" in runs[0]["clients"]["left"]["error"]



def test_a_coordinator_restarted_without_session_leaves_no_empty_session_folder(lab):
    lab.start_server()
    lab.start_client("left")
    _wait_state(lab, "left", "idle")
    assert handle("run", "start", "--connect", lab.endpoint, "--at", "+0.2s")[0] == 0
    _wait_state(lab, "left", "recording")
    lab.server.kill()
    lab.start_server(session=None)  # adopts session s1 from the client: nothing else is left behind
    wait_until(lambda: (_status(lab).get("run") or {}).get("number") == 1, 20, "run 1 adopted")
    assert os.listdir(lab.server_dir) == ["s1"]
    code, out, err = handle("run", "stop", "--connect", lab.endpoint, "--at", "+0.2s")
    assert code == 0, out + err


def _fill(folder, leave: int) -> None:
    """Fill the disk of ``folder``, then free ``leave`` bytes again."""
    filler = folder / "filler"
    with open(filler, "wb", buffering=0) as f:
        try:
            while f.write(b"\0" * 4096):
                pass
        except OSError:
            pass
    os.truncate(filler, max(0, os.path.getsize(filler) - leave))


@pytest.mark.parametrize("leave", [0, 8192], ids=["full", "nearly-full"])
def test_a_prepare_on_a_full_disk_is_refused_with_the_free_space_named(tiny_disk, lab, leave):
    lab.start_server()
    lab.start_client("left")
    _wait_state(lab, "left", "idle")
    _fill(tiny_disk, leave)
    free = os.statvfs(tiny_disk).f_bavail * os.statvfs(tiny_disk).f_frsize
    code, out, err = handle("run", "start", "--connect", lab.endpoint, "--at", "+0.2s")
    text = out + err
    assert code != 0 and "disk full" in text, text
    assert f"{free} bytes free" in text or f"{free // 1024} KiB free" in text, (free, text)
    run = json.load(open(os.path.join(lab.server_dir, "s1", "session.json")))["runs"][0]
    assert run["state"] == "failed" and not run["clients"]["left"]["prepared"]
    assert not [p for p in os.listdir(tiny_disk) if p.endswith((".xml", ".mcap"))] and \
        not os.path.exists(tiny_disk / "s1" / "run-001")
    os.remove(tiny_disk / "filler")  # room again: the next run records
    code, out, err = handle("run", "start", "--connect", lab.endpoint, "--at", "+0.2s")
    assert code == 0, out + err
