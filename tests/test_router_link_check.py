"""A room router's check of its link: it re-opens when it is linked to another router but the
coordinator's declarations never came over the link, and only then.

Real Zenoh routers on loopback: ``up`` plays the coordinator's router, ``room`` the room
router whose session the check watches; the coordinator's queryable and status subscriber
are declared (or not) by a client of ``up``.
"""

from __future__ import annotations

import threading
import time

import pytest

from acq_common import messages
from acq_common.zenoh_config import ZenohSettings
from acq_server.access import Roles
from acq_server.credentials import init_lab, issue
from acq_server.router import LinkCheck, coordinator_declarations
from tests.support.zenoh_router import endpoint, wait_until

K = messages.Keys()
WAIT_S = 0.6  # the check's first wait, short for the test (the router's is LINK_CHECK_S)


@pytest.fixture
def linked():
    """(up, room, coordinator client of up): two routers, ``room`` connected to ``up``."""
    import zenoh

    ep = endpoint()
    with zenoh.open(ZenohSettings(listen=[ep]).router_config()) as up, \
            zenoh.open(ZenohSettings(listen=[endpoint()], connect=[ep]).router_config()) as room, \
            zenoh.open(ZenohSettings(connect=[ep]).client_config()) as coord:
        wait_until(lambda: bool(list(room.info.routers_zid())), 10, "the room router linked")
        yield up, room, coord


def _check(room, reload: threading.Event, wait_s: float = WAIT_S) -> tuple[LinkCheck, threading.Event]:
    check = LinkCheck(reload, wait_s=wait_s)
    return check, check.watch(room, [K.time], [K.client_status("can")])


def test_declarations_there_no_reopen(linked):
    _, room, coord = linked
    q = coord.declare_queryable(K.time, lambda query: None)
    sub = coord.declare_subscriber(K.status_any, lambda sample: None)
    reload = threading.Event()
    check, done = _check(room, reload)
    try:
        assert not reload.wait(4 * WAIT_S), "re-opened although the coordinator's declarations had come"
    finally:
        done.set()
        q.undeclare()
        sub.undeclare()
    assert check.wait_s == WAIT_S


def test_linked_without_the_declarations_reopens_then_waits_longer(linked, caplog):
    reload = threading.Event()
    check, done = _check(linked[1], reload)
    t0 = time.monotonic()
    try:
        assert reload.wait(10), "no re-open while linked without the coordinator's declarations"
        assert time.monotonic() - t0 >= WAIT_S
        assert "without any of the coordinator's declarations" in caplog.text
        assert check.wait_s == 2 * WAIT_S  # the next re-open, if this one does not help, waits twice as long
    finally:
        done.set()


@pytest.mark.parametrize("missing", ["queryable", "subscriber"])
def test_some_declarations_only_is_said_not_reopened(linked, missing, caplog):
    """Fewer rights at the coordinator's router than this router's roles file gives its room (a name
    revoked there first) is no loss: the router says so and stays open."""
    caplog.set_level("INFO", logger="handle.router")
    _, room, coord = linked
    kept = (coord.declare_subscriber(K.status_any, lambda sample: None) if missing == "queryable"
            else coord.declare_queryable(K.time, lambda query: None))
    reload = threading.Event()
    _, done = _check(room, reload)
    try:
        assert not reload.wait(4 * WAIT_S)
        gone = K.time if missing == "queryable" else K.client_status("can")
        assert f"without the coordinator's declarations for {gone} only" in caplog.text
    finally:
        done.set()
        kept.undeclare()


def test_not_linked_no_reopen():
    """Alone (the other routers down), a router does not re-open: nothing it could get back."""
    import zenoh

    with zenoh.open(ZenohSettings(listen=[endpoint()], connect=[endpoint()]).router_config()) as alone:
        reload = threading.Event()
        _, done = _check(alone, reload)
        try:
            assert not reload.wait(4 * WAIT_S)
        finally:
            done.set()


def test_the_declarations_checked_are_those_of_the_rooms_names(tmp_path):
    creds = str(tmp_path)
    init_lab(creds)
    for name, role in (("coordinator", "coordinator"), ("can", "client"), ("bob", "operator"),
                       ("screen", "viewer"), ("glove", "client")):
        issue(creds, name, role)
    issue(creds, "room-b", "router", members=["can", "bob"])
    issue(creds, "room-s", "router", members=["screen"])
    issue(creds, "room-0", "router")
    roles = Roles.load(f"{creds}/roles.toml")
    assert sorted(roles.rooms["room-b"]) == ["bob", "can"]

    def of(room: str) -> tuple[list[str], list[str]]:
        return coordinator_declarations(ZenohSettings(roles_file=f"{creds}/roles.toml",
                                                      tls_certificate=f"{creds}/{room}.pem"))
    assert of("room-b") == (sorted([K.time, K.coord_status, K.coord_cmd]), [K.client_status("can")])
    assert of("room-s") == ([K.coord_status], [])
    assert of("room-0") == ([], [])  # a router without a room: its link carries nothing to check
