"""Post-hoc labels: labelled intervals added to a collected run, beside its recordings.

A run's labels live in ``run-NNN/labels.json``; the recordings are never
opened for writing, so labelling a session changes no byte of any XML or MCAP
file. Every label keeps its provenance (who, when, with what), and every
change is appended to the file's ``history``, so an edit or a removal can be
traced::

    {"format": "handle-labels", "version": 1, "session": "pilot-01", "run": 3,
     "timebase": "coordinator",
     "labels": [{"id": 1, "label": "P3", "start_ns": ..., "end_ns": ..., "note": "",
                 "by": "alice", "created_ns": ..., "tool": "handle label", "edited_ns": null}],
     "history": [{"t_ns": ..., "action": "add", "id": 1, "by": "alice", "before": null}]}

Times are Unix nanoseconds of the coordinator clock (the timebase of the run's
scheduled start and stop in ``session.json``). The file is rewritten
atomically.
"""

from __future__ import annotations

import getpass
import json
import os
import time
from dataclasses import asdict, dataclass
from typing import Any

from acq_common.errors import LabelError, ProtocolError
from acq_common.folders import run_dir
from acq_common.messages import check_name, check_text

LABELS_FILE = "labels.json"
FORMAT = "handle-labels"
VERSION = 1
TOOL = "handle label"


@dataclass(frozen=True)
class Label:
    """One labelled interval ``[start_ns, end_ns)`` on the coordinator timebase, with its provenance.

    ``end_ns == start_ns`` is an instant. ``by`` is the annotator: several
    annotators label one run independently, each label keeping its own."""

    id: int
    label: str
    start_ns: int
    end_ns: int
    note: str = ""
    by: str = ""
    created_ns: int = 0
    tool: str = TOOL
    edited_ns: int | None = None

    @property
    def duration_s(self) -> float:
        return (self.end_ns - self.start_ns) / 1e9

    @property
    def instant(self) -> bool:
        return self.end_ns == self.start_ns


def labels_path(session_dir: str, run: int) -> str:
    return os.path.join(session_dir, run_dir(run), LABELS_FILE)


def read_labels(session_dir: str, run: int) -> list[Label]:
    """The labels of one run (none when it has no labels file)."""
    return [Label(**d) for d in _read(labels_path(session_dir, run), session_dir, run)["labels"]]


def _read(path: str, session_dir: str, run: int) -> dict[str, Any]:
    if not os.path.exists(path):
        return {"format": FORMAT, "version": VERSION, "session": os.path.basename(os.path.normpath(session_dir)),
                "run": run, "timebase": "coordinator", "labels": [], "history": []}
    try:
        with open(path, encoding="utf-8") as f:
            doc = json.load(f)
    except (OSError, json.JSONDecodeError) as exc:
        raise LabelError(f"{path}: cannot read the labels file: {exc}") from exc
    if not isinstance(doc, dict) or doc.get("format") != FORMAT or not isinstance(doc.get("labels"), list):
        raise LabelError(f"{path}: not a handle labels file")
    known = set(Label.__dataclass_fields__)
    for d in doc["labels"]:
        if not isinstance(d, dict) or not {"id", "label", "start_ns", "end_ns"} <= set(d) or set(d) - known:
            raise LabelError(f"{path}: malformed label {d!r}")
    return doc


def _write(path: str, doc: dict[str, Any]) -> None:
    if not os.path.isdir(os.path.dirname(path)):
        raise LabelError(f"{os.path.dirname(path)}: no such run folder")
    tmp = path + ".tmp"
    try:
        with open(tmp, "w", encoding="utf-8") as f:
            json.dump(doc, f, indent=1)
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, path)
    except OSError as exc:
        raise LabelError(f"cannot write {path}: {exc.strerror}") from exc


def _check_interval(start_ns: int, end_ns: int) -> None:
    if not isinstance(start_ns, int) or not isinstance(end_ns, int) or end_ns < start_ns:
        raise LabelError(f"a label's end must come after its start, or equal it for an instant "
                         f"(start {start_ns}, end {end_ns})")


def default_author() -> str:
    try:
        return getpass.getuser()
    except (KeyError, OSError):
        return "unknown"


def add_label(session_dir: str, run: int, label: str, start_ns: int, end_ns: int, *, note: str = "",
              by: str | None = None, tool: str = TOOL) -> Label:
    """Add a labelled interval to a run; returns it with its new id."""
    path = labels_path(session_dir, run)
    doc = _read(path, session_dir, run)
    _check_interval(start_ns, end_ns)
    now = time.time_ns()
    new = Label(id=max([d["id"] for d in doc["labels"]] + [0]) + 1, label=_name(label),
                start_ns=int(start_ns), end_ns=int(end_ns), note=_note(note), by=by or default_author(),
                created_ns=now, tool=tool)
    doc["labels"].append(asdict(new))
    doc["history"].append({"t_ns": now, "action": "add", "id": new.id, "by": new.by, "before": None})
    _write(path, doc)
    return new


def edit_label(session_dir: str, run: int, label_id: int, *, label: str | None = None, start_ns: int | None = None,
               end_ns: int | None = None, note: str | None = None, by: str | None = None) -> Label:
    """Change a label's name, interval or note; the previous version goes into the history."""
    path = labels_path(session_dir, run)
    doc = _read(path, session_dir, run)
    i, old = _find(doc, label_id, path)
    changed = {**old}
    if label is not None:
        changed["label"] = _name(label)
    if start_ns is not None:
        changed["start_ns"] = int(start_ns)
    if end_ns is not None:
        changed["end_ns"] = int(end_ns)
    if note is not None:
        changed["note"] = _note(note)
    _check_interval(changed["start_ns"], changed["end_ns"])
    now = time.time_ns()
    changed["edited_ns"] = now
    doc["labels"][i] = changed
    doc["history"].append({"t_ns": now, "action": "edit", "id": label_id, "by": by or default_author(), "before": old})
    _write(path, doc)
    return Label(**changed)


def remove_label(session_dir: str, run: int, label_id: int, *, by: str | None = None, reason: str = "") -> Label:
    """Remove a label (it stays in the history, with the reason)."""
    path = labels_path(session_dir, run)
    doc = _read(path, session_dir, run)
    i, old = _find(doc, label_id, path)
    del doc["labels"][i]
    doc["history"].append({"t_ns": time.time_ns(), "action": "remove", "id": label_id, "by": by or default_author(),
                           "before": old, "reason": _note(reason)})
    _write(path, doc)
    return Label(**old)


def _find(doc: dict[str, Any], label_id: int, path: str) -> tuple[int, dict[str, Any]]:
    for i, d in enumerate(doc["labels"]):
        if d["id"] == label_id:
            return i, d
    raise LabelError(f"{path}: no label {label_id} (labels: {', '.join(str(d['id']) for d in doc['labels']) or 'none'})")


def _name(label: str) -> str:
    try:
        return check_name(label, "label")
    except ProtocolError as exc:
        raise LabelError(str(exc)) from exc


def _note(text: str) -> str:
    try:
        return check_text(text, "note", 1000)
    except ProtocolError as exc:
        raise LabelError(str(exc)) from exc
