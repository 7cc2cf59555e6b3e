"""The wire protocol between the coordinator, the acquisition clients and operator tools.

Everything lives under one key prefix (default ``handle``)::

    <prefix>/clients/<id>             liveliness token of a connected client
    <prefix>/clients/<id>/cmd         queryable: commands to the client (JSON)
    <prefix>/clients/<id>/files       queryable: list and read recorded files
    <prefix>/clients/<id>/status      publication, about 1 Hz and on every change (JSON)
    <prefix>/clients/<id>/live/<dev>/<signal>   decimated live samples (JSON, may drop)
    <prefix>/coord/time               queryable: coordinator clock for 4-timestamp probes
    <prefix>/coord/cmd                queryable: operator commands (JSON)
    <prefix>/explore/<what>           active exploration: next target, grid, attention map (JSON)

Every message is a JSON object with ``"v": PROTOCOL_VERSION``. A request
carries ``"op"``; a successful reply is ``{"v":.., "ok": true, ...}``, a
failure goes back as a Zenoh error reply ``{"v":.., "ok": false, "error": ..}``.
File chunks are the one binary reply: raw bytes, with the JSON description in
the attachment.

Anything that arrives from the network is untrusted: :func:`decode` bounds the
size and checks the structure, :func:`check_name` accepts only short names of
a safe character set (they become file and key names), and :func:`check_relpath`
accepts only ``run-NNN/<name>.<ext>`` paths below a session folder.
"""

from __future__ import annotations

import json
import re
import threading
import time
from dataclasses import dataclass
from typing import Any, TypeVar

from acq_common.errors import HandleError, NoReplyError, ProtocolError, RefusedError, RemoteError
from acq_common.folders import run_number

PROTOCOL_VERSION = 1
DEFAULT_PREFIX = "handle"
DEFAULT_PORT = 7447
DEFAULT_CONNECT = f"tcp/127.0.0.1:{DEFAULT_PORT}"
DEFAULT_LISTEN = f"tcp/127.0.0.1:{DEFAULT_PORT}"  # beyond loopback only with credentials

MAX_MESSAGE_BYTES = 64 * 1024  # requests and status publications; file chunks are separate
MAX_REPLY_BYTES = 4 * 1024 * 1024  # replies (a coordinator status with many clients)
MAX_NAME_LEN = 64
MAX_NOTE_LEN = 4096
CHUNK_BYTES = 512 * 1024
MAX_CHUNK_BYTES = 4 * 1024 * 1024

_NAME_RE = re.compile(r"[A-Za-z0-9][A-Za-z0-9_.\-]*")

# client states, as reported in status messages
IDLE = "idle"  # connected, no run
PREPARED = "prepared"  # files open, device streaming, waiting for the start time
RECORDING = "recording"  # start time passed, samples going to files
STOPPING = "stopping"  # stop scheduled (samples still written until the stop time)
ERROR = "error"  # last run ended with an error (files are closed)
CLIENT_STATES = (IDLE, PREPARED, RECORDING, STOPPING, ERROR)

CLIENT_OPS = ("ping", "state", "prepare", "start", "stop", "abort", "note")
FILE_OPS = ("list", "read")
COORD_OPS = ("status", "run_start", "run_stop", "note", "collect", "experiment")


REFUSED_WITHIN_S = 0.5  # a query that ends with no reply this fast was not waiting for anyone
# A prepared client keeps its samples of the last this long until the start comes: a start
# that reaches it after its instant (a busy lab network or machine) still cuts at the instant.
START_HOLD_NS = 10_000_000_000


# -- keys ----------------------------------------------------------------------
@dataclass(frozen=True)
class Keys:
    """Key expressions under one prefix."""

    prefix: str = DEFAULT_PREFIX

    def __post_init__(self) -> None:
        for part in self.prefix.split("/"):
            check_name(part, "key prefix part")

    def client(self, cid: str) -> str:
        return f"{self.prefix}/clients/{check_name(cid, 'client id')}"

    @property
    def clients_any(self) -> str:
        return f"{self.prefix}/clients/*"

    def client_cmd(self, cid: str) -> str:
        return f"{self.client(cid)}/cmd"

    def client_files(self, cid: str) -> str:
        return f"{self.client(cid)}/files"

    def client_status(self, cid: str) -> str:
        return f"{self.client(cid)}/status"

    @property
    def status_any(self) -> str:
        return f"{self.prefix}/clients/*/status"

    def live(self, cid: str, stream: str) -> str:
        return f"{self.client(cid)}/live/{stream}"

    def live_any(self, cid: str = "*") -> str:
        return f"{self.prefix}/clients/{cid}/live/**"

    def live_stream(self, stream: str, cid: str = "*") -> str:
        """One stream's live samples of client ``cid`` (``*``: of every client)."""
        return f"{self.prefix}/clients/{cid if cid == '*' else check_name(cid, 'client id')}/live/{stream}"

    def explore(self, what: str) -> str:
        """Outputs of ``handle explore live``: ``target``, ``grid``, ``attention``."""
        return f"{self.prefix}/explore/{check_name(what, 'exploration output')}"

    @property
    def time(self) -> str:
        return f"{self.prefix}/coord/time"

    @property
    def coord_cmd(self) -> str:
        return f"{self.prefix}/coord/cmd"

    @property
    def coord_status(self) -> str:
        return f"{self.prefix}/coord/status"

    def client_id_of(self, key: str) -> str:
        """The client id in ``<prefix>/clients/<id>[/...]`` (validated)."""
        head = f"{self.prefix}/clients/"
        if not key.startswith(head):
            raise ProtocolError(f"key {key!r} is not under {head}")
        return check_name(key[len(head):].split("/", 1)[0], "client id")


# -- validation ---------------------------------------------------------------
def check_name(value: Any, what: str = "name") -> str:
    """A safe short name (client id, session, run name): letters, digits, ``_ . -``.

    Must start with a letter or digit, at most 64 characters; no path
    separators, no ``..``, nothing a shell, a file system or a key expression
    would treat specially.
    """
    if not isinstance(value, str):
        raise ProtocolError(f"{what} must be a string, not {type(value).__name__}")
    if not value:
        raise ProtocolError(f"{what} is empty")
    if len(value) > MAX_NAME_LEN:
        raise ProtocolError(f"{what} is {len(value)} characters long (at most {MAX_NAME_LEN})")
    if "/" in value or "\\" in value:
        raise ProtocolError(f"{what} {value!r} contains a path separator")
    if ".." in value:
        raise ProtocolError(f"{what} {value!r} contains '..'")
    if not _NAME_RE.fullmatch(value):
        raise ProtocolError(
            f"{what} {value!r} has unsafe characters (use letters, digits, '_', '.', '-'; start with a letter or digit)"
        )
    return value



def check_relpath(value: Any) -> str:
    """A file path inside a session folder: ``run-NNN/<client>.<xml|mcap>``."""
    if not isinstance(value, str):
        raise ProtocolError(f"file path must be a string, not {type(value).__name__}")
    if value.startswith(("/", "\\")) or (len(value) > 1 and value[1] == ":"):
        raise ProtocolError(f"file path {value!r} is absolute")
    parts = value.split("/")
    if len(parts) != 2 or run_number(parts[0]) is None:
        raise ProtocolError(f"file path {value!r} is not of the form run-NNN/<client>.<xml|mcap>")
    if ".." in value:
        raise ProtocolError(f"file path {value!r} contains '..'")
    stem, dot, ext = parts[1].rpartition(".")
    if not dot or ext not in ("xml", "mcap"):
        raise ProtocolError(f"file path {value!r} must end in .xml or .mcap")
    check_name(stem, "file name")
    return value


def check_int(value: Any, what: str, *, lo: int | None = None, hi: int | None = None) -> int:
    if not isinstance(value, int) or isinstance(value, bool):
        raise ProtocolError(f"{what} must be an integer, not {value!r}")
    if (lo is not None and value < lo) or (hi is not None and value > hi):
        raise ProtocolError(f"{what} {value} is out of range [{lo}, {hi}]")
    return value


def check_text(value: Any, what: str, limit: int = MAX_NOTE_LEN) -> str:
    if not isinstance(value, str):
        raise ProtocolError(f"{what} must be a string, not {type(value).__name__}")
    if len(value) > limit:
        raise ProtocolError(f"{what} is {len(value)} characters long (at most {limit})")
    if any(ord(c) < 32 and c not in "\t\n" for c in value):
        raise ProtocolError(f"{what} contains control characters")
    return value


# -- encoding ------------------------------------------------------------------
def encode(msg: dict[str, Any], *, limit: int = MAX_MESSAGE_BYTES) -> bytes:
    """A message as JSON bytes, with the protocol version."""
    out = json.dumps({"v": PROTOCOL_VERSION, **msg}, separators=(",", ":")).encode()
    if len(out) > limit:
        raise ProtocolError(f"message of {len(out)} bytes exceeds {limit}")
    return out


def decode(payload: bytes | bytearray | memoryview | None, *, ops: tuple[str, ...] | None = None,
           limit: int = MAX_MESSAGE_BYTES) -> dict[str, Any]:
    """Parse and check one message; ``ops`` restricts the accepted ``op`` values (requests)."""
    if payload is None or len(payload) == 0:
        raise ProtocolError("empty message")
    if len(payload) > limit:
        raise ProtocolError(f"message of {len(payload)} bytes exceeds {limit}")
    try:
        msg = json.loads(bytes(payload))
    except (UnicodeDecodeError, json.JSONDecodeError) as exc:
        raise ProtocolError(f"malformed JSON: {exc}") from exc
    if not isinstance(msg, dict):
        raise ProtocolError(f"message must be a JSON object, not {type(msg).__name__}")
    if msg.get("v") != PROTOCOL_VERSION:
        raise ProtocolError(f"protocol version {msg.get('v')!r} is not supported (this side speaks {PROTOCOL_VERSION})")
    if ops is not None:
        op = msg.get("op")
        if op not in ops:
            raise ProtocolError(f"unknown op {op!r} (expected one of {', '.join(ops)})")
    return msg


def ok(**fields: Any) -> bytes:
    return encode({"ok": True, **fields}, limit=MAX_REPLY_BYTES)


def error(message: str, **fields: Any) -> bytes:
    return encode({"ok": False, "error": message, **fields})


def request(op: str, **fields: Any) -> bytes:
    return encode({"op": op, **fields})


# -- request/reply over Zenoh ---------------------------------------------------
def call(zsession, key: str, op: str, /, *, timeout: float = 5.0, raw: bool = False, **fields: Any):
    """Send one request and return the decoded reply (or, with ``raw``, ``(bytes, info)``).

    Commands use congestion control BLOCK, so they are never dropped under
    back-pressure. Raises :class:`RemoteError` for an error reply (its message is the
    other side's own) and :class:`NoReplyError` when nobody answered within ``timeout``
    seconds; both carry ``key`` and ``op``, and their messages speak of the command, not
    of key names, since they reach the operator.
    """
    import zenoh

    t0 = time.monotonic()
    replies = zsession.get(
        key,
        payload=request(op, **fields),
        timeout=timeout,
        congestion_control=zenoh.CongestionControl.BLOCK,
        target=zenoh.QueryTarget.BEST_MATCHING,
    )
    for reply in replies:
        return _reply_result(reply, key, op, raw)
    if time.monotonic() - t0 < min(REFUSED_WITHIN_S, timeout / 2):
        raise _tagged(RefusedError(f"no reply to {op!r} at once: refused by the lab's access control (this "
                                   "credential's role does not allow it; see docs/security.md), or nobody serves it"),
                      key, op)
    raise _tagged(NoReplyError(f"no reply to {op!r} within {timeout:g} s"), key, op)


_Tagged = TypeVar("_Tagged", RemoteError, NoReplyError)


def _tagged(exc: _Tagged, key: str, op: str) -> _Tagged:
    exc.key, exc.op = key, op
    return exc


def _reply_result(reply, key: str, op: str, raw: bool = False):
    """The decoded success reply; raises :class:`RemoteError` (or :class:`NoReplyError` for
    Zenoh's own timeout reply) for an error reply."""
    if reply.ok is not None:
        data = reply.ok.payload.to_bytes()
        if raw:
            att = reply.ok.attachment
            return data, decode(att.to_bytes()) if att is not None else {}
        return decode(data, limit=MAX_REPLY_BYTES)
    err = reply.err.payload.to_bytes()
    if err == b"Timeout":  # Zenoh's own error reply when the query's time is up
        raise _tagged(NoReplyError(f"no reply to {op!r} in time"), key, op)
    try:
        msg = decode(err)
        text = str(msg.get("error", "unknown error"))
    except ProtocolError:
        text = err.decode("utf-8", "replace")[:500]
    raise _tagged(RemoteError(text), key, op)


SENDERS = 4  # threads issuing the queries of one call_many (see there)


def call_many(zsession, keys: dict[str, str], op: str, /, *, timeout: float = 5.0,
              on_result=None, **fields: Any) -> dict[str, dict[str, Any] | HandleError]:
    """Send one request to many keys at once and wait for all of them, with one deadline.

    Every query is issued before any reply is awaited, so N clients cost one
    round trip plus the slowest client's work, not N round trips. Returns
    ``{name: decoded reply | HandleError}`` (a :class:`RemoteError` for an error
    reply, a :class:`NoReplyError` for silence until the deadline, both with
    ``key`` and ``op`` as :func:`call` gives them); nothing is raised for one
    client's failure. ``on_result(name, result)``, when given, is called as each
    result arrives, in Zenoh's network thread (so it must be quick and never
    wait), so callers can report them one by one.

    It returns within ``timeout`` (plus a second's grace) whatever the network does. The
    queries are issued from a few threads of their own (:data:`SENDERS`): a query to a
    client whose link is congested (a starved client that reads nothing) waits in Zenoh
    for room (congestion control BLOCK, up to Zenoh's ``wait_before_close``), and such a
    client must hold up neither the others' queries nor the answer. A query not issued
    by the deadline is not issued at all and is reported as not sent.
    """
    import zenoh

    payload = request(op, **fields)
    out: dict[str, dict[str, Any] | HandleError] = {}
    lock = threading.Lock()
    all_done = threading.Event()
    pending = set(keys)

    def finish(name: str, result) -> None:
        with lock:
            if name not in pending:
                return  # a second reply, the end of a query already answered, or past the deadline
            pending.discard(name)
            out[name] = result
            if not pending:
                all_done.set()
        if on_result is not None:
            on_result(name, result)

    def silence(key: str) -> NoReplyError:
        return _tagged(NoReplyError(f"no reply to {op!r} within {timeout:g} s"), key, op)

    def handlers(name: str, key: str):
        def on_reply(reply) -> None:
            try:
                finish(name, _reply_result(reply, key, op))
            except HandleError as exc:
                finish(name, exc)

        def on_end() -> None:
            finish(name, silence(key))
        # Run in Zenoh's own thread (they only decode and store): handing each reply to a
        # Python thread first made 256 replies take three times as long.
        return zenoh.handlers.Callback(on_reply, on_end, indirect=False)

    if not keys:
        return out
    deadline = time.monotonic() + timeout
    unsent: list[str] = []

    todo = iter(keys.items())

    def send() -> None:
        while True:
            with lock:
                item = next(todo, None)
                if item is not None and deadline - time.monotonic() <= 0:
                    unsent.append(item[0])
                    continue
            if item is None:
                return
            name, key = item
            zsession.get(key, handlers(name, key), payload=payload, timeout=max(0.01, deadline - time.monotonic()),
                         congestion_control=zenoh.CongestionControl.BLOCK, target=zenoh.QueryTarget.BEST_MATCHING)
    for i in range(min(SENDERS, len(keys))):
        threading.Thread(target=send, name=f"call-{op}-{i}", daemon=True).start()
    all_done.wait(max(0.0, deadline - time.monotonic()) + 1.0)
    with lock:  # past the deadline (or a query Zenoh never finished): silence, or never sent
        late = {name: silence(keys[name]) for name in pending}
        for name in unsent:
            if name in late:
                late[name] = _tagged(NoReplyError(f"{op!r} not sent within {timeout:g} s (the queries before it "
                                                  "waited for congested network links)"), keys[name], op)
        out.update(late)
        pending.clear()
    if on_result is not None:
        for name, result in late.items():
            on_result(name, result)
    return out


def serve(query, handle, ops: tuple[str, ...], log=None) -> None:
    """Answer one query: decode, ``handle(msg) -> bytes | (bytes, attachment)``, reply or reply_err.

    A bad request, or a handler raising a :class:`HandleError`, produces an
    error reply with a clear message and changes nothing.
    """
    try:
        payload = query.payload.to_bytes() if query.payload is not None else b""
        msg = decode(payload, ops=ops)
        out = handle(msg)
        if isinstance(out, tuple):
            query.reply(query.key_expr, out[0], attachment=out[1])
        else:
            query.reply(query.key_expr, out)
    except HandleError as exc:
        query.reply_err(error(str(exc)))
    except Exception as exc:  # a bug must still answer, not leave the caller waiting
        if log is not None:
            log.exception("handler for %s failed", query.key_expr)
        query.reply_err(error(f"internal error: {type(exc).__name__}: {exc}"))
