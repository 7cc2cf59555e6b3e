"""A room's Zenoh router: the clients of one room or subnet connect to it, and it peers with
the coordinator's router (and other rooms' routers), so one coordinator runs a lab spread
over several rooms.

``handle router --listen tcp/0.0.0.0:7447 --connect tcp/lab-server:7447`` runs one. It
carries no lab logic: commands, status, live data, file chunks and time probes are routed
through it by Zenoh (routers link-state route between each other), so a client behind it
works exactly as one connected to the coordinator, one router hop further away.

With ``--roles`` it enforces the lab's ``roles.toml`` on the sessions it admits, as the
coordinator's router does (:func:`acq_server.access.acl_config`); the coordinator's router
link is the one whose certificate is a coordinator's. Zenoh cannot change the access
control of a running router, so a reload (SIGHUP, :func:`serve_router`'s ``reload``) closes
the router and opens it again with the files as they are then: every session reconnects
and a name taken out of the files is refused from then on. Two safeguards re-open it as
well, against declarations Zenoh was seen to lose between routers with access control
(docs/topology.md): a lost link to another router that comes back (:func:`_watch_relinks`),
and a link up without any of the coordinator's declarations (:class:`LinkCheck`).
"""

from __future__ import annotations

import json
import logging
import threading
import time

from acq_common import messages
from acq_common.errors import ConfigError, HandleError
from acq_common.zenoh_config import ZenohSettings, open_session

from .access import Roles, acl_config
from .credentials import common_name

log = logging.getLogger("handle.router")

# After a link to another router came up, the coordinator's declarations (its queryables this
# room may ask) reach this router within a second on a loaded machine; missing for this long,
# they were lost and the router re-opens. Each re-open that did not bring them waits twice as
# long (the coordinator itself may be down), up to the cap.
LINK_CHECK_S = 3.0
LINK_CHECK_MAX_S = 60.0
LINK_POLL_S = 0.2


def router_config(settings: ZenohSettings):
    """The room router's Zenoh config: ``settings``' router config, with the access control of
    its roles file, and its own certificate shown to the routers it connects to."""
    conf = settings.router_config()
    if not settings.roles_file:
        return conf
    if not (settings.tls_mtls and settings.tls_certificate and settings.tls_private_key and settings.tls_root_ca):
        raise ConfigError("a room router with --roles needs mutual TLS (--mtls, --tls-cert, --tls-key, --tls-ca): "
                          "the routers tell each other apart by their certificates (handle certs issue DIR NAME "
                          "--role router)")
    conf.insert_json5("transport/link/tls/connect_certificate", json.dumps(settings.tls_certificate))
    conf.insert_json5("transport/link/tls/connect_private_key", json.dumps(settings.tls_private_key))
    conf.insert_json5("access_control", json.dumps(acl_config(Roles.load(settings.roles_file), settings.prefix)))
    return conf


def serve_router(settings: ZenohSettings, stop: threading.Event, *, on_ready=None,
                 reload: threading.Event | None = None) -> None:
    """Run a router with ``settings`` (``listen`` for its room, ``connect`` to the other routers) until ``stop``.

    Each time ``reload`` is set, the roles and password files are read again and the router
    is re-opened with them (a file that does not load is logged and the running router kept).
    """
    if not settings.connect:
        raise ConfigError("a room router needs --connect to the coordinator's router (or another room's router)")
    reload = reload or threading.Event()
    conf = router_config(settings)
    check = LinkCheck(reload) if settings.roles_file else None
    while True:
        with open_session(conf, "room router") as session:
            log.info("router %s up: listening on %s, peering with %s", session.info.zid(),
                     ", ".join(settings.listen), ", ".join(settings.connect))
            relinks = _watch_relinks(session, reload) if check is not None else None
            checking = check.watch(session, *coordinator_declarations(settings)) if check is not None else None
            if on_ready is not None:
                on_ready(session)
            conf = _wait_for_reload(settings, stop, reload, conf)
            if checking is not None:
                checking.set()
            if relinks is not None:
                relinks.undeclare()
            if conf is None:
                return
            t0 = time.monotonic()
        log.info("router closed for a reload in %.0f ms; opening it again", (time.monotonic() - t0) * 1e3)


def _watch_relinks(session, reload: threading.Event):
    """Re-open the router when a lost link to another router comes back.

    With access control, the declarations a room router passes on when its link to the
    coordinator's router comes back (its clients' presence and queryables) were seen lost:
    after a re-opened coordinator's router, one room's client stayed unseen and its
    commands unanswered while its statuses still flowed (docs/topology.md gives how often).
    Re-opened, the room router links first and its clients then reconnect and declare
    themselves again, as at a start. The declarations the other way (the coordinator's, which
    this router's clients need) :class:`LinkCheck` checks.
    """
    import zenoh

    lost: set[str] = set()

    def on_transport(ev) -> None:
        if ev.transport.whatami != zenoh.WhatAmI.ROUTER:
            return
        log.info("link to router %s %s", ev.transport.zid, "lost" if ev.kind == zenoh.SampleKind.DELETE else "up")
        if ev.kind == zenoh.SampleKind.DELETE:
            lost.add("router")
        elif lost:
            lost.clear()
            log.warning("a link to router %s came back: re-opening so that every session of this room "
                        "declares itself again", ev.transport.zid)
            reload.set()
    return session.info.declare_transport_events_listener(on_transport, history=False)


def coordinator_declarations(settings: ZenohSettings) -> tuple[list[str], list[str]]:
    """What the coordinator's router tells this room router of, as keys to check: the coordinator's
    queryables its room's names may ask (its link's ``-routed`` rules, :func:`acq_server.access.acl_config`),
    and the status keys of its room's clients (the coordinator subscribes to every client's status)."""
    try:
        room = common_name(settings.tls_certificate or "")
        roles = Roles.load(settings.roles_file or "")
    except HandleError as exc:
        log.warning("no check of the coordinator's declarations on this router's links: %s", exc)
        return [], []
    acl = acl_config(roles, settings.prefix)
    rules = {r["id"]: r for r in acl["rules"]}
    ids: list[str] = next((p["rules"] for p in acl["policies"] if p["id"] == f"router-{room}-policy"), [])
    asked = sorted({k for rid in ids if rid.endswith("-routed") for k in rules[rid]["key_exprs"]})
    keys = messages.Keys(settings.prefix)
    statuses = sorted(keys.client_status(m) for m in roles.rooms.get(room, []) if roles.names.get(m) == "client")
    return asked, statuses


class LinkCheck:
    """Re-open the router when a link to another router is up but the coordinator's declarations
    never came over it.

    With access control, declarations passed between routers right after one of them
    re-opened were seen lost (docs/topology.md gives how often): the room's clients were then
    unreachable and their statuses went nowhere while every link was up. This router's own
    queriers on ``keys`` (:func:`coordinator_keys`) tell whether it knows the coordinator's
    queryables; missing :data:`LINK_CHECK_S` after a link came up, the router re-opens, and
    its clients reconnect and declare themselves again, as at a start.
    """

    def __init__(self, reload: threading.Event, wait_s: float = LINK_CHECK_S) -> None:
        self.reload = reload
        self.first_s = self.wait_s = wait_s  # doubled by each re-open that did not help, reset once they are there

    def watch(self, session, asked: list[str], statuses: list[str]) -> threading.Event:
        """Check ``session`` in a thread until the returned event is set: ``asked`` are queryables of
        the coordinator, ``statuses`` keys it subscribes to (:func:`coordinator_declarations`)."""
        done = threading.Event()
        ends = {**{k: session.declare_querier(k) for k in asked}, **{k: session.declare_publisher(k) for k in statuses}}
        if ends:
            threading.Thread(target=self._run, args=(session, ends, done), name="link-check", daemon=True).start()
        return done

    def _run(self, session, ends: dict, done: threading.Event) -> None:
        missing_since, told, had = None, False, False
        while not done.wait(LINK_POLL_S):
            try:
                linked = bool(session.info.routers_zid())
                missing = [k for k, e in ends.items() if not e.matching_status.matching]
            except Exception:  # the session is closing
                return
            if not linked or not missing:
                if not missing and not had:
                    log.info("the coordinator's declarations are here%s", "" if missing_since is None else
                             f", {time.monotonic() - missing_since:.1f} s after the link came up")
                    had = True
                missing_since = None
                if not missing:
                    self.wait_s = self.first_s
                continue
            now = time.monotonic()
            missing_since = missing_since or now
            if now - missing_since < self.wait_s:
                continue
            # Some keys only: this room's rights at the coordinator's router may be fewer than its
            # roles file says (a name revoked there first); nothing at all: the declarations were lost.
            if len(missing) < len(ends):
                if not told:
                    log.info("linked without the coordinator's declarations for %s only", ", ".join(missing))
                    told = True
                continue
            log.warning("linked to router(s) %s for %.1f s without any of the coordinator's declarations (%s): "
                        "re-opening so that they pass again", ", ".join(str(z) for z in session.info.routers_zid()),
                        now - missing_since, ", ".join(missing))
            self.wait_s = max(self.wait_s, min(2 * self.wait_s, LINK_CHECK_MAX_S))
            self.reload.set()
            return


def _wait_for_reload(settings: ZenohSettings, stop: threading.Event, reload: threading.Event, conf):
    """The next config once ``reload`` is set (None once ``stop`` is)."""
    while not stop.is_set():
        if reload.wait(0.2):
            reload.clear()
            try:
                return router_config(settings)
            except ConfigError as exc:
                log.error("reload refused, the router goes on with the files it had: %s", exc)
    return None
