"""The coordinator's audit log (SESSION/audit.jsonl) against a real router with password logins:
each operator command with who gave it and the reply, the refusals the coordinator sees, and
never a password. (Through room routers with certificates: tests/test_rooms_security.py.)"""

from __future__ import annotations

import json
import os
import time

import pytest

from acq_common import messages
from acq_common.zenoh_config import ZenohSettings, open_session
from acq_server.coordinator import Coordinator
from acq_server.credentials import add_user, init_lab
from tests.support.zenoh_router import endpoint, handle, wait_until
from tests.test_security import _Client


def _events(coord) -> list[dict]:
    with open(os.path.join(coord.session.folder, "audit.jsonl"), encoding="utf-8") as f:
        return [json.loads(line) for line in f]


@pytest.fixture
def secure(tmp_path):
    creds = str(tmp_path / "creds")
    init_lab(creds)
    for name, role in (("glove", "client"), ("alice", "operator"), ("screen", "viewer")):
        add_user(creds, name, role)
    ep = endpoint()
    settings = ZenohSettings(listen=[ep], dictionary_file=os.path.join(creds, "users.txt"),
                             roles_file=os.path.join(creds, "roles.toml"))
    with Coordinator(str(tmp_path / "server"), settings, session="au") as coord:
        yield coord, creds, ep


def _cli(creds, ep, user, *args):
    return handle(*args, "--connect", ep, "--timeout", "5", "--user", user,
                  "--password-file", os.path.join(creds, f"{user}.pw"))


def test_commands_are_written_with_who_and_the_reply_and_no_password(secure):
    coord, creds, ep = secure
    internal = open(os.path.join(coord._private, "users.txt")).read()  # the coordinator's own login too
    code, out, err = _cli(creds, ep, "alice", "run", "note", "calibration done")
    assert code == 1 and "no run in progress" in err, err  # refused by the coordinator: written as refused
    code, _, err = _cli(creds, ep, "alice", "status")
    assert code == 0, err
    code, _, err = _cli(creds, ep, "screen", "run", "stop")  # refused by the router: the coordinator never sees it
    assert code == 1 and "not allowed" in err
    with open_session(ZenohSettings(connect=[ep], user="alice", password=open(os.path.join(creds, "alice.pw")).read()
                                    .strip()).client_config(wait=False), "alice") as z:
        with pytest.raises(messages.RemoteError):  # a program that puts secrets into a command's fields
            messages.call(z, coord.keys.coord_cmd, "note", text="x", password="hunter2-secret",
                   by={"name": "alice", "session": str(z.zid()), "api_key": "k-123-secret"})
    events = _events(coord)
    cmds = [e for e in events if e["event"] == "command"]
    assert [(e["op"], e["by"]["name"], e["reply"]["ok"]) for e in cmds] == [("note", "alice", False)] * 2
    assert "no run in progress" in cmds[0]["reply"]["error"] and cmds[0]["fields"] == {"text": "calibration done"}
    assert cmds[0]["by"]["session"] and cmds[0]["by"]["certificate"] is None  # a password login: no certificate
    assert all(e["event"] != "command" or e["op"] != "run_stop" for e in events)
    assert any(e["event"] == "session" and e["kind"] == "opened" for e in events)
    text = open(os.path.join(coord.session.folder, "audit.jsonl")).read()
    secrets = {line.split(":", 1)[1] for line in (open(os.path.join(creds, "users.txt")).read() + internal).split()}
    assert len(secrets) == 4 and not [s for s in secrets if s in text]
    assert "hunter2-secret" not in text and "k-123-secret" not in text and "password" not in text
    assert json.load(open(coord.session.path))["audit"] == "audit.jsonl"
    code, out, err = handle("audit", coord.session.folder)
    assert code == 0 and "command" in out and "calibration done" in out, err
    code, out, err = handle("audit", os.path.dirname(coord.session.folder), "--json")  # the data folder
    assert code == 0 and len(out.splitlines()) == len(events) + 0, out  # one session: no header line


def test_a_client_whose_declarations_are_dropped_is_written(secure, tmp_path):
    coord, creds, ep = secure
    pw = open(os.path.join(creds, "glove.pw")).read().strip()
    c = _Client("cube", str(tmp_path / "impostor"), ZenohSettings(connect=[ep], user="glove", password=pw))
    try:
        wait_until(lambda: any(e["event"] == "unseen_client" and e["client"] == "cube" for e in _events(coord)), 20,
                   "the unseen client in the audit log")
    finally:
        c.close()


def test_a_refused_offset_jump_is_written(tmp_path):
    ep = endpoint()
    with Coordinator(str(tmp_path / "server"), ZenohSettings(listen=[ep]), session="j1") as coord:
        glove = _Client("glove", str(tmp_path / "glove"), ZenohSettings(connect=[ep]))
        try:
            assert coord.wait_for_clients(["glove"], 15)
            wait_until(lambda: glove.client.estimate is not None, 10, "a first offset estimate")
            coord.run_start(at_s=0.2)
            wait_until(lambda: glove.client.state() == messages.RECORDING, 10, "recording")
            coord._entities[0].undeclare()  # the genuine time service goes away, something answers 5 s ahead

            def forged(query):
                t = time.time_ns() + 5 * 10**9
                query.reply(query.key_expr, messages.encode({"ok": True, "t2": t, "t3": t}))
            fake = coord.z.declare_queryable(coord.keys.time, forged)
            wait_until(lambda: any(e["event"] == "offset_jump_refused" for e in _events(coord)), 20,
                       "the refused jump in the audit log")
            jump = next(e for e in _events(coord) if e["event"] == "offset_jump_refused")
            assert jump["client"] == "glove" and jump["jumps"] >= 1 and "not applied" in jump["warning"]
            coord.run_stop(at_s=0.2)
            fake.undeclare()
        finally:
            glove.close()
