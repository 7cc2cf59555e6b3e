"""The coordinator's audit log: who did what, and every refusal the coordinator can see.

One JSON object a line, appended to ``<data>/<session>/audit.jsonl`` (the session's
manifest names it under ``audit``) and never rewritten::

    {"t_ns": ..., "event": "command", "op": "run_start", "by": {...}, "fields": {...}, "reply": {...}}
    {"t_ns": ..., "event": "session", "kind": "opened", "session": "<zid>", "whatami": "client", "certificate": "alice"}
    {"t_ns": ..., "event": "offset_jump_refused", "client": "glove", "jumps": 2, "warning": "..."}
    {"t_ns": ..., "event": "unseen_client", "client": "cube", "detail": "..."}

``by`` is the identity the command states (its login or certificate name, and its
session's Zenoh id) with, where the coordinator's router holds that session's link
itself, the certificate name the router checked (``certificate``). The router's own
refusals (a login or certificate not accepted, a message a role may not send) are
dropped inside Zenoh without a word to the coordinator and cannot be written here
(docs/security.md). Nothing secret is written: fields whose name speaks of a password,
a key or a secret are left out of every event, whatever the sender put there.
"""

from __future__ import annotations

import json
import os
import re
import threading
import time
from typing import Any, Callable, Iterator

from acq_common.errors import SessionError
from formats.base import write_all

AUDIT_FILE = "audit.jsonl"
SECRET_FIELD = re.compile(r"pass|secret|key|token|credential", re.I)  # never written, whatever the value
UNSEEN_AFTER_NS = 5_000_000_000  # a client asking the time this long without a presence the coordinator sees
MAX_TEXT = 500  # characters of one text field kept in the log
MAX_UNSEEN = 4096  # client ids followed at once for unseen_client


def _clean(value: Any, depth: int = 0) -> Any:
    """``value`` without secret-named fields, long texts cut, at most four levels deep."""
    if isinstance(value, dict):
        if depth >= 4:
            return "..."
        return {str(k): _clean(v, depth + 1) for k, v in value.items() if not SECRET_FIELD.search(str(k))}
    if isinstance(value, list):
        return [_clean(v, depth + 1) for v in value[:50]]
    if isinstance(value, str):
        return value[:MAX_TEXT]
    return value


class AuditLog:
    """Append-only JSON lines; each :meth:`write` is one ``write`` of a whole line (``O_APPEND``)."""

    def __init__(self, path: str, clock: Callable[[], int] = time.time_ns) -> None:
        self.path = path
        self.clock = clock
        self._lock = threading.Lock()
        self._jumps: dict[str, int] = {}
        self._unseen: dict[str, int] = {}  # client id -> first probe while unseen (t_ns); -1 once written
        try:
            self._fd = os.open(path, os.O_WRONLY | os.O_CREAT | os.O_APPEND, 0o600)
        except OSError as exc:
            raise SessionError(f"cannot open the audit log {path}: {exc.strerror}") from exc

    def write(self, event: str, **fields: Any) -> None:
        line = json.dumps({"t_ns": self.clock(), "event": event, **_clean(fields)}, separators=(",", ":"),
                          default=str) + "\n"
        with self._lock:
            if self._fd >= 0:
                os.write(self._fd, line.encode())

    def move_to(self, path: str) -> None:
        """Go on in ``path`` (the session the coordinator adopted), its lines so far carried over
        first and the old file removed: one session's audit, in one file, nothing lost."""
        with self._lock:
            try:
                fd = os.open(path, os.O_WRONLY | os.O_CREAT | os.O_APPEND, 0o600)
                with open(self.path, "rb") as old, open(fd, "ab", buffering=0, closefd=False) as new:
                    write_all(new, old.read())
            except OSError as exc:
                raise SessionError(f"cannot move the audit log to {path}: {exc.strerror}") from exc
            if self._fd >= 0:
                os.close(self._fd)
            os.remove(self.path)
            self.path, self._fd = path, fd

    def close(self) -> None:
        with self._lock:
            if self._fd >= 0:
                os.close(self._fd)
                self._fd = -1

    # -- what the coordinator sees ----------------------------------------------------------
    def audited(self, handler: Callable[[dict], Any], who: Callable[[dict], dict]) -> Callable[[dict], Any]:
        """``handler`` of operator commands, each command (but ``status``) written with its reply."""
        def run(msg: dict) -> Any:
            op = msg.get("op")
            if op == "status":
                return handler(msg)
            fields = {k: v for k, v in msg.items() if k not in ("v", "op", "by")}
            try:
                out = handler(msg)
            except Exception as exc:
                self.write("command", op=op, by=who(msg), fields=fields, reply={"ok": False, "error": str(exc)})
                raise
            self.write("command", op=op, by=who(msg), fields=fields, reply=_reply_summary(out))
            return out
        return run

    def client_status(self, cid: str, status: dict[str, Any]) -> None:
        """A client's refused offset jumps, each time its count grows."""
        clock = c if isinstance(c := status.get("clock"), dict) else {}
        jumps = clock.get("jumps")
        if isinstance(jumps, int) and jumps > self._jumps.get(cid, 0):
            self._jumps[cid] = jumps
            self.write("offset_jump_refused", client=cid, jumps=jumps, warning=clock.get("warning"))

    def time_probe(self, cid: str, known: bool) -> None:
        """A client that asks the time but whose presence the coordinator does not see (its
        declarations dropped: its id is not its credential's name), once per client."""
        if known:
            self._unseen.pop(cid, None)
            return
        if cid not in self._unseen and len(self._unseen) >= MAX_UNSEEN:
            return  # ids from the network: a flood of made-up ones must not grow this without bound
        first = self._unseen.setdefault(cid, self.clock())
        if first >= 0 and self.clock() - first >= UNSEEN_AFTER_NS:
            self._unseen[cid] = -1
            self.write("unseen_client", client=cid, detail=(
                f"asks the time as client {cid!r} for {UNSEEN_AFTER_NS / 1e9:g} s but its presence does not reach "
                "the coordinator: its declarations are refused (is its id its credential's name, with role client?)"))


def _reply_summary(out: Any) -> dict[str, Any]:
    """The reply's outcome: ok, and per client whether it took the command."""
    raw = out[0] if isinstance(out, tuple) else out
    try:
        reply = json.loads(bytes(raw))
    except (TypeError, ValueError):
        return {"ok": None}
    summary: dict[str, Any] = {"ok": reply.get("ok")}
    for k in ("run", "at_ns", "error"):
        if isinstance(reply.get(k), (int, str)):
            summary[k] = reply[k]
    clients = reply.get("clients")
    if isinstance(clients, dict):
        summary["clients"] = {c: bool(r.get("ok", True)) if isinstance(r, dict) else None for c, r in clients.items()}
    return summary


def session_identity(router, stated: dict | None) -> dict[str, Any]:
    """``stated`` (the command's ``by``), with the certificate name the router checked for that session
    when its link is the router's own (a direct session; behind a room router it is the room's link)."""
    by = dict(stated) if isinstance(stated, dict) else {"name": None}
    zid = by.get("session")
    if router is not None and isinstance(zid, str):
        for link in router.info.links():
            if str(link.zid) == zid:
                by["certificate"] = link.auth_identifier
                if link.auth_identifier and by.get("name") not in (None, link.auth_identifier):
                    by["mismatch"] = True
                break
        else:
            by["link"] = "not the router's own: through a room router"
    return by


def watch_links(router, log: AuditLog):
    """Every session the coordinator's router admits and loses, with the certificate name it checked
    (a room router's link is one session for its room). Undeclare the result to stop."""
    import zenoh

    def on_link(ev) -> None:
        log.write("session", kind="opened" if ev.kind == zenoh.SampleKind.PUT else "closed",
                  session=str(ev.link.zid), certificate=ev.link.auth_identifier, remote=str(ev.link.dst))
    return router.info.declare_link_events_listener(on_link, history=True)


def read(path: str) -> Iterator[dict[str, Any]]:
    """The events of one audit log (a line that does not parse is given as ``{"event": "unreadable"}``)."""
    with open(path, encoding="utf-8") as f:
        for n, line in enumerate(f, 1):
            try:
                yield json.loads(line)
            except json.JSONDecodeError:
                yield {"event": "unreadable", "line": n}


def find(folder: str) -> list[str]:
    """The audit logs of a session folder, or of every session of a data folder."""
    own = os.path.join(folder, AUDIT_FILE)
    if os.path.isfile(own):
        return [own]
    if not os.path.isdir(folder):
        raise SessionError(f"{folder} is not a folder")
    return sorted(p for p in (os.path.join(folder, d, AUDIT_FILE) for d in os.listdir(folder)) if os.path.isfile(p))


def describe(ev: dict[str, Any]) -> str:
    """One line of ``handle audit``."""
    t = ev.get("t_ns")
    when = time.strftime("%Y-%m-%d %H:%M:%S", time.gmtime(t / 1e9)) + f".{t % 10**9 // 10**6:03d}Z" \
        if isinstance(t, int) else "?"
    rest = {k: v for k, v in ev.items() if k not in ("t_ns", "event")}
    return f"{when} {ev.get('event')} {json.dumps(rest, separators=(',', ':'))}"
