"""The wire protocol: names, paths, messages, and request/reply over a real router."""

from __future__ import annotations

import json
import threading

import pytest
from hypothesis import given
from hypothesis import strategies as st

from acq_common import messages
from tests.support.zenoh_router import router_endpoint, zclient, zrouter  # noqa: F401  (fixtures)


# -- names and paths -------------------------------------------------------------------
@pytest.mark.parametrize("name", ["glove", "run-1", "a.b_c-9", "X" * 64, "0"])
def test_safe_names_pass(name):
    assert messages.check_name(name) == name


@pytest.mark.parametrize(
    "name, why",
    [
        ("", "empty"),
        ("../etc", "path separator"),
        ("..", "'..'"),
        ("a..b", "'..'"),
        ("a/b", "path separator"),
        ("a\\b", "path separator"),
        ("/abs", "path separator"),
        (".hidden", "unsafe characters"),
        ("-rf", "unsafe characters"),
        ("a b", "unsafe characters"),
        ("a*", "unsafe characters"),
        ("a$", "unsafe characters"),
        ("é", "unsafe characters"),
        ("x" * 65, "65 characters"),
        (5, "must be a string"),
        (None, "must be a string"),
    ],
)
def test_unsafe_names_rejected_with_reason(name, why):
    with pytest.raises(messages.ProtocolError, match="client id") as exc:
        messages.check_name(name, "client id")
    assert why in str(exc.value)


@given(st.text(max_size=80))
def test_any_accepted_name_is_a_plain_file_name(text):
    try:
        messages.check_name(text)
    except messages.ProtocolError:
        return
    assert "/" not in text and "\\" not in text and ".." not in text
    assert text not in (".", "") and len(text) <= messages.MAX_NAME_LEN
    assert text[0].isascii() and text[0].isalnum()


@pytest.mark.parametrize("path", ["run-001/glove.xml", "run-123456/g.mcap"])
def test_relpaths_pass(path):
    assert messages.check_relpath(path) == path


@pytest.mark.parametrize(
    "path",
    ["/etc/passwd", "run-001/../x.xml", "../run-001/a.xml", "run-001/a/b.xml", "run-1/a.xml",
     "run-001/a.txt", "run-001/.xml", "C:/x.xml", "run-001\\a.xml", "run-001/a..xml", 7],
)
def test_bad_relpaths_rejected(path):
    with pytest.raises(messages.ProtocolError):
        messages.check_relpath(path)


def test_keys_and_client_id_extraction():
    k = messages.Keys("lab1")
    assert k.client_cmd("glove") == "lab1/clients/glove/cmd"
    assert k.live("glove", "cyberglove/joints") == "lab1/clients/glove/live/cyberglove/joints"
    assert k.client_id_of("lab1/clients/glove/status") == "glove"
    with pytest.raises(messages.ProtocolError):
        k.client_id_of("lab1/clients/../status")
    with pytest.raises(messages.ProtocolError):
        k.client_id_of("other/clients/glove")
    with pytest.raises(messages.ProtocolError):
        messages.Keys("bad prefix")
    with pytest.raises(messages.ProtocolError):
        k.client("a/b")


# -- messages ---------------------------------------------------------------------------
def test_encode_decode_roundtrip():
    msg = messages.decode(messages.request("prepare", session="s1", run=3), ops=messages.CLIENT_OPS)
    assert msg == {"v": messages.PROTOCOL_VERSION, "op": "prepare", "session": "s1", "run": 3}


@pytest.mark.parametrize(
    "payload, match",
    [
        (b"", "empty message"),
        (b"{not json", "malformed JSON"),
        (b"\xff\xfe", "malformed JSON"),
        (b"[1, 2]", "must be a JSON object"),
        (b'{"op": "ping"}', "protocol version None"),
        (b'{"v": 99, "op": "ping"}', "protocol version 99"),
        (b'{"v": 1, "op": "format_disk"}', "unknown op 'format_disk'"),
        (b'{"v": 1}', "unknown op None"),
        (b" " * (messages.MAX_MESSAGE_BYTES + 1), "exceeds"),
    ],
)
def test_bad_messages_rejected(payload, match):
    with pytest.raises(messages.ProtocolError, match=match):
        messages.decode(payload, ops=messages.CLIENT_OPS)


def test_oversized_message_not_encoded():
    with pytest.raises(messages.ProtocolError, match="exceeds"):
        messages.encode({"text": "x" * messages.MAX_MESSAGE_BYTES})


def test_check_text_and_int():
    assert messages.check_text("a\tnote\n", "note") == "a\tnote\n"
    with pytest.raises(messages.ProtocolError, match="control characters"):
        messages.check_text("bell\x07", "note")
    with pytest.raises(messages.ProtocolError, match="at most"):
        messages.check_text("x" * (messages.MAX_NOTE_LEN + 1), "note")
    with pytest.raises(messages.ProtocolError, match="integer"):
        messages.check_int(True, "run")
    with pytest.raises(messages.ProtocolError, match="out of range"):
        messages.check_int(0, "run", lo=1)


# -- request/reply over a real router ---------------------------------------------------
class _Service:
    """A queryable that records what it was asked and changes state only on valid input."""

    def __init__(self, session, key):
        self.applied: list[dict] = []
        self.lock = threading.Lock()
        self.q = session.declare_queryable(key, self.on_query)

    def on_query(self, query):
        messages.serve(query, self.handle, ("ping", "set", "boom"))

    def handle(self, msg):
        if msg["op"] == "boom":
            raise RuntimeError("kaboom")
        if msg["op"] == "set":
            name = messages.check_name(msg.get("name"), "name")
            with self.lock:
                self.applied.append({"name": name})
        return messages.ok(echo=msg["op"])


def test_call_reply_and_errors(zrouter, zclient):
    svc = _Service(zrouter, "handle/test/cmd")
    try:
        assert messages.call(zclient, "handle/test/cmd", "ping")["echo"] == "ping"
        assert messages.call(zclient, "handle/test/cmd", "set", name="ok")["ok"] is True
        with pytest.raises(messages.RemoteError, match="contains a path separator"):
            messages.call(zclient, "handle/test/cmd", "set", name="../../etc")
        with pytest.raises(messages.RemoteError, match="unknown op 'rm'"):
            messages.call(zclient, "handle/test/cmd", "rm")
        with pytest.raises(messages.RemoteError, match="internal error: RuntimeError: kaboom"):
            messages.call(zclient, "handle/test/cmd", "boom")
        assert svc.applied == [{"name": "ok"}]  # the bad requests changed nothing
    finally:
        svc.q.undeclare()


def test_malformed_payload_gets_error_reply(zrouter, zclient):
    svc = _Service(zrouter, "handle/test/cmd")
    try:
        replies = list(zclient.get("handle/test/cmd", payload=b"{garbage", timeout=3.0))
        assert len(replies) == 1 and replies[0].err is not None
        msg = json.loads(replies[0].err.payload.to_bytes())
        assert msg["ok"] is False and "malformed JSON" in msg["error"]
        assert svc.applied == []
    finally:
        svc.q.undeclare()


def test_no_reply_is_a_clear_error(zclient):
    # nobody serves it: the query ends at once, not after the timeout
    with pytest.raises(messages.NoReplyError, match="no reply to 'ping'") as info:
        messages.call(zclient, "handle/clients/nobody/cmd", "ping", timeout=0.3)
    assert "handle/" not in str(info.value)  # key names stay out of what users read...
    assert (info.value.key, info.value.op) == ("handle/clients/nobody/cmd", "ping")  # ...but travel with it


# -- configuration ----------------------------------------------------------------------
def test_zenoh_table_paths_relative_to_the_file(tmp_path):
    from acq_common.zenoh_config import ZenohSettings

    s = ZenohSettings.from_table(
        {"connect": "tls/lab:7447", "prefix": "lab2", "tls": {"root_ca": "certs/ca.pem"},
         "auth": {"user": "glove", "password": "pw"}, "lease_ms": 2000}, str(tmp_path))
    assert s.connect == ["tls/lab:7447"] and s.prefix == "lab2" and s.lease_ms == 2000
    assert s.tls_root_ca == str(tmp_path / "certs" / "ca.pem")


@pytest.mark.parametrize(
    "table, match",
    [
        ({"listen": 7447}, "list of endpoint strings"),
        ({"lissten": ["tcp/0.0.0.0:7447"]}, "unknown keys in \\[zenoh\\]: lissten"),
    ],
)
def test_bad_zenoh_tables(table, match):
    from acq_common.errors import ConfigError
    from acq_common.zenoh_config import ZenohSettings

    with pytest.raises(ConfigError, match=match):
        ZenohSettings.from_table(table)


def test_bad_security_settings_are_clear(tmp_path):
    from acq_common.errors import ConfigError
    from acq_common.zenoh_config import ZenohSettings

    with pytest.raises(ConfigError, match="needs both a user and a password"):
        ZenohSettings(user="glove").client_config()
    with pytest.raises(ConfigError, match="TLS root CA file .*missing.pem.* does not exist"):
        ZenohSettings(tls_root_ca=str(tmp_path / "missing.pem")).client_config()
    with pytest.raises(ConfigError, match="TLS private key file None does not exist"):
        ZenohSettings(tls_certificate=__file__).router_config()


def test_bad_toml_file(tmp_path):
    from acq_common.errors import ConfigError
    from acq_common.zenoh_config import load_toml

    (tmp_path / "lab.toml").write_text("[zenoh\nlisten = 1")
    with pytest.raises(ConfigError, match="is not valid TOML"):
        load_toml(tmp_path / "lab.toml")
    with pytest.raises(ConfigError, match="cannot read config"):
        load_toml(tmp_path / "nope.toml")


def test_at_delays():
    from acq_common.errors import ConfigError
    from acq_server.commands import parse_at

    assert parse_at("+0.5s") == 0.5 and parse_at("2") == 2.0 and parse_at("+500ms") == 0.5
    for bad in ("soon", "-1s", "+1h", ""):
        with pytest.raises(ConfigError, match="give a delay"):
            parse_at(bad)


def test_call_many_sends_every_request_before_any_reply(zrouter, zclient):
    """Each service holds its query until all N have arrived: only a fan-out that sends
    every request before awaiting replies can complete; a silent and a failing key get
    their own error, one by one, without holding up the others."""
    n = 24
    arrived: list = []
    all_in = threading.Event()
    lock = threading.Lock()

    def hold(query):
        with lock:
            arrived.append(query)
            if len(arrived) == n:
                all_in.set()
        threading.Thread(target=answer, args=(query,), daemon=True).start()

    def answer(query):
        if all_in.wait(10):
            with query:
                messages.serve(query, lambda msg: messages.ok(echo=msg["op"]), ("boom",))

    qs = [zrouter.declare_queryable(f"handle/fan/{i}", hold) for i in range(n)]
    bad = _Service(zrouter, "handle/fan/bad")
    keys = {f"s{i}": f"handle/fan/{i}" for i in range(n)} | {"silent": "handle/fan/nobody", "bad": "handle/fan/bad"}
    seen = []
    try:
        out = messages.call_many(zclient, keys, "boom", timeout=5.0, on_result=lambda name, r: seen.append(name))
        assert all(out[f"s{i}"] == {"v": 1, "ok": True, "echo": "boom"} for i in range(n)), out
        assert isinstance(out["silent"], messages.NoReplyError) and "no reply to 'boom'" in str(out["silent"])
        assert (out["silent"].key, out["silent"].op) == ("handle/fan/nobody", "boom")
        assert isinstance(out["bad"], messages.RemoteError) and "kaboom" in str(out["bad"])
        assert out["bad"].key == "handle/fan/bad"
        assert sorted(seen) == sorted(keys)  # each result reported once
    finally:
        for q in qs:
            q.undeclare()
        bad.q.undeclare()


_HOLDER = r'''
import sys

import zenoh

from acq_common.zenoh_config import ZenohSettings

held = []
with zenoh.open(ZenohSettings(connect=[sys.argv[1]]).client_config()) as z:
    q = z.declare_queryable("handle/fan/stuck", held.append)  # never answers
    print("ready", flush=True)
    sys.stdin.read()
'''


def test_call_many_returns_by_its_deadline_past_a_congested_link(router_endpoint, zrouter, zclient):
    """A client too starved to read its socket (here: a process stopped with SIGSTOP) makes
    every query to it wait in Zenoh for room (congestion control BLOCK, 5 s before Zenoh
    closes the link). The fan-out still answers by its deadline: the live services' replies,
    and the congested one reported by name as silent."""
    import os
    import signal
    import subprocess
    import sys
    import time

    import zenoh

    from replay.processes import REPO

    holder = subprocess.Popen([sys.executable, "-c", _HOLDER, router_endpoint], cwd=REPO,
                              stdin=subprocess.PIPE, stdout=subprocess.PIPE)
    services = [_Service(zclient, f"handle/fan/live{i}") for i in range(8)]
    try:
        assert holder.stdout.readline().strip() == b"ready"
        messages.call_many(zrouter, {"stuck": "handle/fan/stuck"}, "ping", timeout=0.5)  # the route is known
        os.kill(holder.pid, signal.SIGSTOP)
        since = [time.monotonic()]

        def fill():  # big queries until one waits for room: the link is congested
            while True:
                since[0] = time.monotonic()
                zrouter.get("handle/fan/stuck", lambda r: None, payload=b"x" * (1 << 20), timeout=30,
                            congestion_control=zenoh.CongestionControl.BLOCK)
                if time.monotonic() - since[0] > 1.0:
                    return
        filler = threading.Thread(target=fill, daemon=True)
        filler.start()
        deadline = time.monotonic() + 30
        while time.monotonic() - since[0] < 0.5:  # until a query of the filler has waited for room a while
            assert filler.is_alive() and time.monotonic() < deadline, "the link never congested"
            time.sleep(0.05)
        keys = {"stuck": "handle/fan/stuck"} | {f"s{i}": f"handle/fan/live{i}" for i in range(8)}
        t0 = time.monotonic()
        out = messages.call_many(zrouter, keys, "ping", timeout=2.0)
        took = time.monotonic() - t0
        assert took < 3.0, f"call_many took {took:.1f} s with a 2 s deadline"
        assert all(out[f"s{i}"]["ok"] is True for i in range(8)), out
        assert isinstance(out["stuck"], messages.NoReplyError) and out["stuck"].key == "handle/fan/stuck"
    finally:
        os.kill(holder.pid, signal.SIGCONT)
        holder.stdin.close()
        try:
            holder.wait(10)
        except subprocess.TimeoutExpired:
            holder.kill()
            holder.wait()
        for s in services:
            s.q.undeclare()
