"""A room's Zenoh router: the clients of one room or subnet connect to it, and it peers with
the coordinator's router (and other rooms' routers), so one coordinator runs a lab spread
over several rooms.

``handle router --listen tcp/0.0.0.0:7447 --connect tcp/lab-server:7447`` runs one. It
carries no lab logic: commands, status, live data, file chunks and time probes are routed
through it by Zenoh (routers link-state route between each other), so a client behind it
works exactly as one connected to the coordinator, one router hop further away.
"""

from __future__ import annotations

import logging
import threading

from acq_common.errors import ConfigError
from acq_common.zenoh_config import ZenohSettings, open_session

log = logging.getLogger("handle.router")


def serve_router(settings: ZenohSettings, stop: threading.Event, *, on_ready=None) -> None:
    """Run a router with ``settings`` (``listen`` for its room, ``connect`` to the other routers) until ``stop``."""
    if not settings.connect:
        raise ConfigError("a room router needs --connect to the coordinator's router (or another room's router)")
    with open_session(settings.router_config(), "room router") as session:
        log.info("router %s up: listening on %s, peering with %s", session.info.zid(),
                 ", ".join(settings.listen), ", ".join(settings.connect))
        if on_ready is not None:
            on_ready(session)
        stop.wait()
