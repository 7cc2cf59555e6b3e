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
and a name taken out of the files is refused from then on.
"""

from __future__ import annotations

import json
import logging
import threading
import time

from acq_common.errors import ConfigError
from acq_common.zenoh_config import ZenohSettings, open_session

from .access import Roles, acl_config

log = logging.getLogger("handle.router")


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
    while True:
        with open_session(conf, "room router") as session:
            log.info("router %s up: listening on %s, peering with %s", session.info.zid(),
                     ", ".join(settings.listen), ", ".join(settings.connect))
            relinks = _watch_relinks(session, reload) if settings.roles_file else None
            if on_ready is not None:
                on_ready(session)
            conf = _wait_for_reload(settings, stop, reload, conf)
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
    themselves again, as at a start.
    """
    import zenoh

    lost: set[str] = set()

    def on_transport(ev) -> None:
        if ev.transport.whatami != zenoh.WhatAmI.ROUTER:
            return
        if ev.kind == zenoh.SampleKind.DELETE:
            lost.add("router")
        elif lost:
            lost.clear()
            log.warning("a link to router %s came back: re-opening so that every session of this room "
                        "declares itself again", ev.transport.zid)
            reload.set()
    return session.info.declare_transport_events_listener(on_transport, history=False)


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
