"""The coordinator's view of the clients: who is connected, and what each reports.

Fed by two Zenoh subscriptions: liveliness tokens (``<prefix>/clients/<id>``
appear when a client connects and vanish when its session ends, within
milliseconds for a dead process or at lease expiry for a cut link) and status
publications. Every id and message from the network is validated; a bad one
is counted and logged, never stored.
"""

from __future__ import annotations

import logging
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

from acq_common import messages

log = logging.getLogger("handle.registry")


@dataclass
class ClientEntry:
    """One client as the coordinator knows it."""

    id: str
    alive: bool = False
    status: dict[str, Any] | None = None
    joined_ns: int = 0
    lost_ns: int | None = None
    status_ns: int = 0  # coordinator clock when the last status arrived
    joins: int = 0
    # Statuses this client published that never reached the registry while it stayed connected
    # (its ``seq`` skipped them): the coordinator's status ring was full and dropped the oldest.
    statuses_missed: int = 0
    _seq: tuple[int, int] | None = None  # (joins, seq) of the last status taken

    def to_dict(self) -> dict[str, Any]:
        st = self.status or {}
        return {
            "id": self.id, "alive": self.alive, "state": st.get("state", "unknown") if self.alive else "lost",
            "device": st.get("device"), "joined_ns": self.joined_ns, "lost_ns": self.lost_ns,
            "status_age_s": round((time.time_ns() - self.status_ns) / 1e9, 2) if self.status_ns else None,
            "joins": self.joins, "statuses_missed": self.statuses_missed, "status": st,
        }


class Registry:
    """Thread-safe table of clients; ``wait(pred)`` blocks until a condition on it holds."""

    def __init__(self, keys: messages.Keys, *, on_status: Callable[[str, dict], None] | None = None,
                 on_presence: Callable[[str, bool], None] | None = None,
                 clock: Callable[[], int] = time.time_ns) -> None:
        self.keys = keys
        self.clock = clock
        self.clients: dict[str, ClientEntry] = {}
        self.rejected = 0
        self.statuses_missed = 0  # all clients' (ClientEntry.statuses_missed)
        self._cond = threading.Condition()
        self._on_status = on_status
        self._on_presence = on_presence

    # -- zenoh callbacks -----------------------------------------------------------
    def on_liveliness(self, sample) -> None:
        import zenoh

        key = str(sample.key_expr)
        try:
            cid = self.keys.client_id_of(key)
        except messages.ProtocolError as exc:
            self._reject(key, exc)
            return
        if key != self.keys.client(cid):
            return  # a token deeper in the tree is not a client
        with self._cond:
            e = self.clients.setdefault(cid, ClientEntry(cid))
            if sample.kind == zenoh.SampleKind.PUT:
                if not e.alive:
                    e.joins += 1
                    e.joined_ns = self.clock()
                e.alive, e.lost_ns = True, None
                log.info("client %s connected", cid)
            else:
                e.alive, e.lost_ns = False, self.clock()
                log.warning("client %s lost", cid)
            self._cond.notify_all()
        if self._on_presence is not None:
            self._on_presence(cid, sample.kind == zenoh.SampleKind.PUT)

    def on_status(self, sample) -> None:
        key = str(sample.key_expr)
        try:
            cid = self.keys.client_id_of(key)
            msg = messages.decode(sample.payload.to_bytes())
            self._check_status(cid, msg)
        except messages.ProtocolError as exc:
            self._reject(key, exc)
            return
        with self._cond:
            e = self.clients.setdefault(cid, ClientEntry(cid))
            if not e.alive:  # status before (or without) the token: it is talking, so it is there
                e.alive, e.lost_ns = True, None
                e.joins += 1
                e.joined_ns = self.clock()
            e.status, e.status_ns = msg, self.clock()
            self._count_missed(e, msg.get("seq"))
            self._cond.notify_all()
        if self._on_status is not None:
            self._on_status(cid, msg)

    def _count_missed(self, e: ClientEntry, seq: Any) -> None:
        """Statuses skipped in a client's ``seq`` while it stayed connected (lock held)."""
        if not isinstance(seq, int) or isinstance(seq, bool):
            return
        if e._seq is not None and e._seq[0] == e.joins and seq > e._seq[1] + 1:
            n = seq - e._seq[1] - 1
            e.statuses_missed += n
            self.statuses_missed += n
            log.warning("%d status(es) of %s dropped before the registry took them (%d in all): the "
                        "coordinator fell behind and its status ring was full", n, e.id, self.statuses_missed)
        e._seq = (e.joins, seq)

    @staticmethod
    def _check_status(cid: str, msg: dict[str, Any]) -> None:
        if msg.get("id") != cid:
            raise messages.ProtocolError(f"status of {cid} names itself {msg.get('id')!r}")
        if msg.get("state") not in messages.CLIENT_STATES:
            raise messages.ProtocolError(f"status of {cid} has unknown state {msg.get('state')!r}")
        for k in ("run", "last_run"):
            run = msg.get(k)
            if run is not None:
                if not isinstance(run, dict):
                    raise messages.ProtocolError(f"status of {cid}: {k} must be an object")
                messages.check_name(run.get("session"), "session")
                messages.check_int(run.get("run"), "run", lo=1, hi=999_999)
                _check_counts(cid, k, run.get("counts", {}))
                for f in ("closed", "reason"):
                    if run.get(f) is not None and not isinstance(run.get(f), str):
                        raise messages.ProtocolError(f"status of {cid}: {k}.{f} must be text")
        clock = msg.get("clock")
        if clock is not None:
            if not isinstance(clock, dict):
                raise messages.ProtocolError(f"status of {cid}: clock must be an object")
            for f in ("offset_ns", "error_ns", "delay_ns"):
                messages.check_int(clock.get(f), f"status of {cid}: clock.{f}")

    def _reject(self, key: str, exc: Exception) -> None:
        self.rejected += 1
        log.warning("ignored message on %s: %s", key, exc)

    # -- queries -------------------------------------------------------------------
    def alive(self) -> list[str]:
        with self._cond:
            return sorted(c for c, e in self.clients.items() if e.alive)

    def is_alive(self, cid: str) -> bool:
        """Whether ``cid`` is connected (the time service asks at every probe: no sorting of all)."""
        with self._cond:
            e = self.clients.get(cid)
            return e is not None and e.alive

    def get(self, cid: str) -> ClientEntry | None:
        with self._cond:
            return self.clients.get(cid)

    def snapshot(self) -> dict[str, dict[str, Any]]:
        with self._cond:
            return {c: e.to_dict() for c, e in sorted(self.clients.items())}

    def wait(self, pred: Callable[[dict[str, ClientEntry]], bool], timeout: float) -> bool:
        """Block until ``pred(clients)`` is true (checked on every change) or the timeout."""
        deadline = time.monotonic() + timeout
        with self._cond:
            while not pred(self.clients):
                left = deadline - time.monotonic()
                if left <= 0:
                    return False
                self._cond.wait(left)
            return True


def _check_counts(cid: str, where: str, counts: Any) -> None:
    """Per-stream counts of a status: the coordinator adds and compares these numbers."""
    if not isinstance(counts, dict):
        raise messages.ProtocolError(f"status of {cid}: {where}.counts must be an object")
    for stream, c in counts.items():
        if not isinstance(c, dict):
            raise messages.ProtocolError(f"status of {cid}: {where}.counts[{stream!r}] must be an object")
        messages.check_int(c.get("count"), f"status of {cid}: {where} count", lo=0)
        for f in ("first_t_ns", "last_t_ns"):
            if c.get(f) is not None:
                messages.check_int(c.get(f), f"status of {cid}: {where} {f}")
