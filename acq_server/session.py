"""The session manifest, ``<data>/<session>/session.json``.

One JSON document per session, rewritten atomically (temp file + rename) on
every change, so a coordinator crash leaves the last complete version::

    {"format": "handle-session", "version": 1, "session": "20250101-120000",
     "created_ns": ..., "clients": {"glove": {"device": "cyberglove", ...}},
     "runs": [{"number": 1, "dir": "run-001", "name": "pour", "state": "stopped",
               "scheduled_start_ns": ..., "scheduled_stop_ns": ...,
               "actual_start_ns": ..., "actual_stop_ns": ...,
               "clients": {"glove": {"prepared": true, "closed": "clean", "counts": {...},
                                      "clock": {"offset_ns": ..., "error_ns": ...}, "files": [...]}},
               "notes": [{"t_ns": ..., "text": "..."}]}],
     "notes": [...]}

Times are Unix nanoseconds of the coordinator clock.
"""

from __future__ import annotations

import json
import os
import time
from typing import Any

from acq_common import messages
from acq_common.errors import SessionError
from acq_common.folders import MANIFEST, find_runs, run_dir

MANIFEST_VERSION = 1
RUN_STATES = ("prepared", "running", "stopped", "failed")


def default_session_name(t_ns: int | None = None) -> str:
    return time.strftime("%Y%m%d-%H%M%S", time.localtime((t_ns or time.time_ns()) / 1e9))


class SessionManifest:
    """A session folder and its manifest."""

    def __init__(self, data_dir: str, name: str, doc: dict[str, Any]) -> None:
        self.data_dir = data_dir
        self.name = messages.check_name(name, "session")
        self.doc = doc
        self.created = False  # made by this process (not resumed from its manifest)

    @property
    def folder(self) -> str:
        return os.path.join(self.data_dir, self.name)

    @property
    def path(self) -> str:
        return os.path.join(self.folder, MANIFEST)

    # -- open/save -------------------------------------------------------------------
    @classmethod
    def open(cls, data_dir: str, name: str | None = None) -> "SessionManifest":
        """Load ``<data>/<name>/session.json``, or start a new session of that name."""
        name = messages.check_name(name or default_session_name(), "session")
        path = os.path.join(data_dir, name, MANIFEST)
        if os.path.exists(path):
            try:
                with open(path, encoding="utf-8") as f:
                    doc = json.load(f)
            except (OSError, json.JSONDecodeError) as exc:
                raise SessionError(f"cannot read session manifest {path}: {exc}") from exc
            if doc.get("format") != "handle-session":
                raise SessionError(f"{path} is not a handle session manifest")
            return cls(data_dir, name, doc)
        doc = {"format": "handle-session", "version": MANIFEST_VERSION, "session": name,
               "created_ns": time.time_ns(), "clients": {}, "runs": [], "notes": []}
        s = cls(data_dir, name, doc)
        s.created = True
        s.save()
        return s

    def save(self) -> None:
        os.makedirs(self.folder, exist_ok=True)
        tmp = self.path + ".tmp"
        try:
            with open(tmp, "w", encoding="utf-8") as f:
                # compact: the indented encoding is pure Python, slow with hundreds of clients and
                # runs, and a save holds the document's lock (docs/results/bench_coordinator.md)
                json.dump(self.doc, f, separators=(",", ":"))
                f.write("\n")
                f.flush()
                os.fsync(f.fileno())
            os.replace(tmp, self.path)
        except OSError as exc:
            raise SessionError(f"cannot write session manifest {self.path}: {exc.strerror}") from exc

    # -- content -------------------------------------------------------------------------
    @property
    def runs(self) -> list[dict[str, Any]]:
        return self.doc["runs"]

    def run(self, number: int) -> dict[str, Any]:
        for r in self.runs:
            if r["number"] == number:
                return r
        raise SessionError(f"session {self.name} has no run {number}")

    def has_run(self, number: int) -> bool:
        return any(r["number"] == number for r in self.runs)

    def next_number(self) -> int:
        used = [r["number"] for r in self.runs]
        folders = list(find_runs(self.folder))
        return max(used + folders + [0]) + 1

    def new_run(self, number: int, name: str = "") -> dict[str, Any]:
        if self.has_run(number):
            raise SessionError(f"run {number} already exists in session {self.name}")
        run = {"number": number, "dir": run_dir(number), "name": name, "state": "prepared",
               "created_ns": time.time_ns(), "scheduled_start_ns": None, "scheduled_stop_ns": None,
               "actual_start_ns": None, "actual_stop_ns": None, "clients": {}, "notes": []}
        self.runs.append(run)
        return run

    def current_run(self) -> dict[str, Any] | None:
        for r in reversed(self.runs):
            if r["state"] in ("prepared", "running"):
                return r
        return None

    def note(self, text: str, run: dict[str, Any] | None = None) -> dict[str, Any]:
        entry = {"t_ns": time.time_ns(), "text": text}
        (run["notes"] if run is not None else self.doc["notes"]).append(entry)
        return entry

    def see_client(self, cid: str, status: dict[str, Any]) -> bool:
        """Record a client's identity; True if something changed."""
        entry = {"device": status.get("device"), "device_info": status.get("device_info", {}),
                 "streams": status.get("streams", [])}
        old = self.doc["clients"].get(cid)
        if old is not None and {k: old.get(k) for k in entry} == entry:
            return False
        self.doc["clients"][cid] = {**(old or {"first_seen_ns": time.time_ns()}), **entry}
        return True


def _listdir(path: str) -> list[str]:
    try:
        return os.listdir(path)
    except FileNotFoundError:
        return []
