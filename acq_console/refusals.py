"""Subscriptions the Foxglove server refused, noted from its log.

The Foxglove SDK's WebSocket server sends a new channel's ``advertise`` to each connected
viewer before it registers the channel for that viewer. A viewer that subscribes at once
(Foxglove does, for the topics its panels show) may have its ``subscribe`` handled in
between: the server refuses it ("Unknown channel ID", a status message to the viewer),
logs ``Client ADDR attempted to subscribe to unknown channel: ID``, and the viewer's topic
stays silent although the channel exists and is logged to. The server's log record is the
only sign of it on this side: :class:`RefusedSubscriptions` notes each refused channel id,
and the bridge advertises such a channel again (:meth:`FoxgloveBridge.publish`).
"""

from __future__ import annotations

import logging
import re
import threading

# the Python logger the SDK's Rust log target ``foxglove::websocket::connected_client`` goes to
SERVER_LOGGER = "foxglove.websocket.connected_client"
_REFUSED = re.compile(r"Client (\S+) attempted to subscribe to unknown channel: (\d+)")


class RefusedSubscriptions(logging.Filter):
    """A filter on the server's logger that notes refused subscriptions (the record still goes on).

    ``attach()`` it; :meth:`take` hands the noted ones over (channel id -> viewer address).
    The server logs from its own threads, inside its locks: this only notes, never acts.
    """

    def __init__(self) -> None:
        super().__init__()
        self._lock = threading.Lock()
        self._refused: dict[int, str] = {}

    def attach(self) -> "RefusedSubscriptions":
        logging.getLogger(SERVER_LOGGER).addFilter(self)
        return self

    def detach(self) -> None:
        logging.getLogger(SERVER_LOGGER).removeFilter(self)

    def filter(self, record: logging.LogRecord) -> bool:
        m = _REFUSED.search(record.getMessage())
        if m:
            with self._lock:
                self._refused[int(m[2])] = m[1]
        return True

    def __bool__(self) -> bool:
        return bool(self._refused)

    def take(self) -> dict[int, str]:
        with self._lock:
            refused, self._refused = self._refused, {}
        return refused
