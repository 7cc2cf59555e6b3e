"""What an experiment protocol leaves in ``session.json``, beside the runs.

The operator's program (``handle session run``) tells the coordinator, with
the ``experiment`` operator command, which protocol the session follows, the
operator's verdict on each run (kept, redone, discarded) and every planned run
skipped with its reason::

    "protocol": {"name": "softness-reference", "tasks": [...], "markers": {...}, "started_ns": ...},
    "skipped": [{"t_ns": ..., "item": 4, "name": "p01-reference-hard-1", "meta": {...}, "reason": "..."}],
    "runs": [{..., "experiment": {"task": ..., "condition": ...}, "outcome": {"outcome": "redo", "reason": ...}}]

:func:`apply` checks one such command and changes the session document.
"""

from __future__ import annotations

from typing import Any

from acq_common.errors import ProtocolError
from acq_common.experiment import check_run_meta
from acq_common.messages import check_int, check_name, check_text

from .session import SessionManifest

ACTIONS = ("protocol", "skip", "outcome")
OUTCOMES = ("kept", "redo", "discarded", "interrupted")
MAX_REASON = 1000


def apply(session: SessionManifest, msg: dict[str, Any], now_ns: int) -> dict[str, Any]:
    """Record one ``experiment`` command (``action`` = protocol | skip | outcome); returns the entry."""
    action = msg.get("action")
    if action == "protocol":
        return _protocol(session, msg.get("protocol"), now_ns)
    if action == "skip":
        meta = check_run_meta(msg.get("meta"))
        entry = {"t_ns": now_ns, "item": check_int(msg.get("item"), "item", lo=1, hi=1_000_000),
                 "name": check_name(msg.get("name"), "run name"), "meta": meta, "reason": _reason(msg)}
        session.doc.setdefault("skipped", []).append(entry)
        return entry
    if action == "outcome":
        run = session.run(check_int(msg.get("run"), "run", lo=1, hi=999_999))
        outcome = msg.get("outcome")
        if outcome not in OUTCOMES:
            raise ProtocolError(f"outcome must be one of {', '.join(OUTCOMES)}, not {outcome!r}")
        reason = _reason(msg, required=outcome != "kept")
        run["outcome"] = {"t_ns": now_ns, "outcome": outcome, "reason": reason}
        return {"run": run["number"], **run["outcome"]}
    raise ProtocolError(f"experiment action must be one of {', '.join(ACTIONS)}, not {action!r}")


_PROTOCOL_FIELDS = ("name", "title", "file", "devices", "participants", "markers", "tasks")


def _protocol(session: SessionManifest, desc: Any, now_ns: int) -> dict[str, Any]:
    if not isinstance(desc, dict):
        raise ProtocolError("protocol must be an object (the protocol's description)")
    unknown = sorted(set(desc) - set(_PROTOCOL_FIELDS))
    if unknown:
        raise ProtocolError(f"unknown protocol field(s) {', '.join(map(str, unknown))}")
    entry = {k: _plain(desc[k], k) for k in _PROTOCOL_FIELDS if k in desc}
    entry.update(name=check_name(desc.get("name"), "protocol name"), started_ns=now_ns)
    old = session.doc.get("protocol")
    if old and old.get("name") != entry["name"]:
        session.doc.setdefault("protocols_before", []).append(old)
    session.doc["protocol"] = entry
    return entry


def _plain(value: Any, what: str, depth: int = 0) -> Any:
    """JSON of strings (checked as texts), numbers, lists and objects, at most 4 levels deep."""
    if depth > 4:
        raise ProtocolError(f"protocol {what} is nested too deeply")
    if isinstance(value, str):
        return check_text(value, f"protocol {what}", MAX_REASON)
    if isinstance(value, (bool, int, float)) or value is None:
        return value
    if isinstance(value, list):
        return [_plain(v, what, depth + 1) for v in value]
    if isinstance(value, dict):
        return {check_text(str(k), f"protocol {what} key", 200): _plain(v, what, depth + 1) for k, v in value.items()}
    raise ProtocolError(f"protocol {what} must be plain JSON")


def _reason(msg: dict[str, Any], required: bool = True) -> str:
    reason = check_text(msg.get("reason", ""), "reason", MAX_REASON).strip()
    if required and not reason:
        raise ProtocolError("a reason is required")
    return reason
