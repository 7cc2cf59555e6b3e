"""Revocation without a restart on the coordinator's router (password logins): a user's line taken
out of users.txt, or its name out of roles.toml, is refused after ``reload_access`` (SIGHUP of
``handle server``) while a run goes on; the coordinator's own session logs in again by itself.
(Room routers, certificates and SIGHUP: tests/test_rooms_security.py.)"""

from __future__ import annotations

import os

import pytest

from acq_common import messages
from acq_common.errors import ConfigError
from acq_common.zenoh_config import ZenohSettings, open_session
from acq_server.access import Roles
from acq_server.coordinator import Coordinator
from acq_server.credentials import add_user, init_lab, read_users
from tests.support.zenoh_router import endpoint, wait_until
from tests.test_security import _Client


def test_revoked_logins_are_refused_after_a_reload_while_the_run_goes_on(tmp_path):
    creds = str(tmp_path / "creds")
    init_lab(creds)
    for name, role in (("glove", "client"), ("alice", "operator"), ("bob", "operator"), ("carol", "viewer")):
        add_user(creds, name, role)
    users, roles_path = os.path.join(creds, "users.txt"), os.path.join(creds, "roles.toml")
    ep = endpoint()

    def login(name):
        pw = open(os.path.join(creds, f"{name}.pw")).read().strip()
        return ZenohSettings(connect=[ep], user=name, password=pw)
    with Coordinator(str(tmp_path / "server"), ZenohSettings(listen=[ep], dictionary_file=users,
                                                             roles_file=roles_path), session="rv") as coord:
        glove = _Client("glove", str(tmp_path / "glove"), login("glove"))
        try:
            assert coord.wait_for_clients(["glove"], 15)
            coord.run_start(at_s=0.2)
            wait_until(lambda: glove.client.state() == messages.RECORDING, 10, "recording")
            with open_session(login("bob").client_config(wait=False), "bob") as z:
                assert messages.call(z, coord.keys.coord_cmd, "note", text="bob")["ok"]
            with open_session(login("carol").client_config(wait=False), "carol") as z:
                assert messages.call(z, coord.keys.coord_status, "status")["ok"]
            lines = read_users(users)
            del lines["bob"]  # bob: his line out of users.txt
            with open(users, "w") as f:
                f.write("".join(f"{u}:{p}\n" for u, p in lines.items()))
            roles = Roles.load(roles_path)
            del roles.names["carol"]  # carol: her name out of roles.toml
            roles.save(roles_path)
            down = coord.reload_access()
            assert 0 < down < 5
            with pytest.raises(ConfigError, match="credentials were not accepted"):
                open_session(login("bob").client_config(wait=False), "bob", [ep])
            with open_session(login("carol").client_config(wait=False), "carol") as z:
                with pytest.raises(messages.RefusedError):
                    messages.call(z, coord.keys.coord_status, "status")
            with open_session(login("alice").client_config(wait=False), "alice") as z:  # reconnected coordinator
                wait_until(lambda: _answers(z, coord), 15, "the coordinator's session back through the new router")
            wait_until(lambda: "glove" in coord.registry.alive(), 15, "glove back")
            assert glove.client.state() == messages.RECORDING
            stop = coord.run_stop(at_s=0.2)
            assert stop["clients"]["glove"]["closed"] == "clean"
            with open(roles_path, "a") as f:  # a file that does not load: refused, the running router kept
                f.write("[roles.oops\n")
            with pytest.raises(ConfigError):
                coord.reload_access()
            assert any(e for e in open(os.path.join(coord.session.folder, "audit.jsonl")) if "access_reloaded" in e)
        finally:
            glove.close()


def _answers(z, coord) -> bool:
    try:
        return messages.call(z, coord.keys.coord_status, "status", timeout=2)["ok"]
    except (messages.RefusedError, messages.NoReplyError):  # refused while the coordinator's session is not back yet
        return False
