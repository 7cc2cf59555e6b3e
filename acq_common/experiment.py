"""A run's experiment metadata, as the coordinator and the clients exchange it.

A run started from an experiment protocol carries what it is: its task,
condition, participant (a pseudonymous id) and repetition, and the protocol
it came from. The coordinator stores it in the run's record of
``session.json``; every client writes it into both files' header (under
``config["experiment"]``). :func:`check_run_meta` is the one check both sides
apply to what arrives over the network.
"""

from __future__ import annotations

from typing import Any

from acq_common.errors import ProtocolError

from .messages import check_int, check_name, check_text

# key -> kind: a name (key-expression/file-name safe), a text, or a count
RUN_META_KEYS: dict[str, str] = {
    "protocol": "name", "task": "name", "condition": "name", "participant": "name",
    "repetition": "int", "attempt": "int", "item": "int", "instructions": "text",
}
NOTE_KINDS = ("note", "marker")
MAX_INSTRUCTIONS = 1000


def check_run_meta(value: Any) -> dict[str, Any]:
    """The run metadata ``value`` if it is well formed (known keys, safe values), else ProtocolError."""
    if value is None:
        return {}
    if not isinstance(value, dict):
        raise ProtocolError(f"run metadata must be an object, not {type(value).__name__}")
    unknown = sorted(set(value) - set(RUN_META_KEYS))
    if unknown:
        raise ProtocolError(f"unknown run metadata {', '.join(map(str, unknown))}; known: {', '.join(RUN_META_KEYS)}")
    out: dict[str, Any] = {}
    for key, v in value.items():
        kind = RUN_META_KEYS[key]
        if kind == "name":
            out[key] = check_name(v, key)
        elif kind == "int":
            out[key] = check_int(v, key, lo=0, hi=1_000_000)
        else:
            out[key] = check_text(v, key, MAX_INSTRUCTIONS)
    return out


def check_note_kind(value: Any) -> str:
    """``note`` (free text) or ``marker`` (a label from the protocol's dictionary, or any short tag)."""
    if value is None:
        return "note"
    if value not in NOTE_KINDS:
        raise ProtocolError(f"note kind must be one of {', '.join(NOTE_KINDS)}, not {value!r}")
    return value
