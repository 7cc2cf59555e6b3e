"""The lab as the operator follows it: clients, the run, its verdict, and events worth a line.

:class:`LabWatch` takes what a :class:`~acq_console.feed.LabFeed` hands on (client
statuses, presence, the coordinator's status) and keeps the picture both viewers
show: the Foxglove bridge turns its events into Log messages, the console shows
them in its page.

A run's verdict is the coordinator's own when its run record has one
(``coverage``: ``complete`` / ``incomplete``, with each client's reasons). Otherwise it is
judged here from what the run record and the clients report: a client that
failed, was lost, did not close cleanly, dropped samples, had parse errors, or
wrote no sample of a stream makes the run ``incomplete`` with that reason. While
the run records, the same signs seen in the clients' statuses are its live
warnings.
"""

from __future__ import annotations

import threading
import time
from collections import deque
from dataclasses import dataclass
from typing import Any

from formats.coverage import COMPLETE, INCOMPLETE, run_record_verdict

RECORDING = "recording"  # the verdict of a run still in progress with no warning so far
MAX_EVENTS = 200


@dataclass(frozen=True)
class WatchLine:
    """A line for the operator: ``level`` is ``info``, ``warning`` or ``error``."""

    t_ns: int
    level: str
    text: str

    def to_dict(self) -> dict[str, Any]:
        return {"t_ns": self.t_ns, "level": self.level, "text": self.text}


def run_verdict(run: dict[str, Any], statuses: dict[str, dict[str, Any]] | None = None,
                alive: set[str] | None = None) -> dict[str, Any]:
    """``{"verdict": complete|incomplete|recording, "reasons": [...]}`` of one run record."""
    verdict, reasons = run_record_verdict(run)
    if verdict is not None:
        return {"verdict": verdict, "reasons": reasons, "by": "coordinator"}
    if run.get("state") == "failed":
        reasons = [f"{c}: {e.get('error') or 'did not start'}" for c, e in sorted(run.get("clients", {}).items())
                   if not e.get("started")]
        return {"verdict": INCOMPLETE, "reasons": reasons or ["no client started"], "by": "console"}
    if run.get("state") == "stopped":
        reasons = [r for c, e in sorted(run.get("clients", {}).items()) for r in _closed_problems(c, e)]
    else:
        reasons = _live_problems(run, statuses or {}, alive)
    done = run.get("state") == "stopped"
    verdict = INCOMPLETE if reasons else (COMPLETE if done else RECORDING)
    return {"verdict": verdict, "reasons": reasons, "by": "console"}


def _closed_problems(cid: str, e: dict[str, Any]) -> list[str]:
    out = []
    if e.get("error"):
        out.append(f"{cid}: {e['error']}")
    if e.get("closed") and e["closed"] != "clean":
        out.append(f"{cid}: files closed {e['closed']}" + (f" ({e['reason']})" if e.get("reason") else ""))
    if e.get("dropped"):
        out.append(f"{cid}: {e['dropped']} samples dropped")
    if e.get("parse_errors"):
        out.append(f"{cid}: {e['parse_errors']} parse errors")
    for stream, c in sorted((e.get("counts") or {}).items()):
        if not c.get("count"):
            out.append(f"{cid}: no samples of {stream}")
    return out


def _live_problems(run: dict[str, Any], statuses: dict[str, dict[str, Any]], alive: set[str] | None) -> list[str]:
    out = []
    for cid, e in sorted(run.get("clients", {}).items()):
        if not e.get("started"):
            out.append(f"{cid}: not started ({e.get('error') or 'no reply'})")
            continue
        if alive is not None and cid not in alive:
            out.append(f"{cid}: lost")
            continue
        st = statuses.get(cid) or {}
        if st.get("error"):
            out.append(f"{cid}: {st['error']}")
        if st.get("device_state") == "lost":
            out.append(f"{cid}: device lost")
        base = e.get("_base") or {}
        dropped = (st.get("dropped") or 0) - base.get("dropped", st.get("dropped") or 0)
        errors = (st.get("parse_errors") or 0) - base.get("parse_errors", st.get("parse_errors") or 0)
        if dropped > 0:
            out.append(f"{cid}: {dropped} samples dropped")
        if errors > 0:
            out.append(f"{cid}: {errors} parse errors")
    return out


class LabWatch:
    """The lab's current picture and its event log; thread-safe, fed by a LabFeed's callbacks."""

    def __init__(self, clock=time.time_ns) -> None:
        self.clock = clock
        self._lock = threading.Lock()
        self.statuses: dict[str, dict[str, Any]] = {}
        self.alive: set[str] = set()
        self.coord: dict[str, Any] | None = None
        self.coord_error = ""
        self.events: deque[WatchLine] = deque(maxlen=MAX_EVENTS)
        self._new: list[WatchLine] = []
        self._run_key: tuple | None = None
        self._bases: dict[str, dict[str, int]] = {}  # counters of each client when the run was first seen
        self._notes_seen: set[tuple] = set()
        self._warned: set[str] = set()
        self._first_coord = True

    # -- feed callbacks -------------------------------------------------------------------
    def on_status(self, cid: str, st: dict[str, Any]) -> None:
        with self._lock:
            self.statuses[cid] = st

    def on_presence(self, cid: str, alive: bool) -> None:
        with self._lock:
            was = cid in self.alive
            (self.alive.add if alive else self.alive.discard)(cid)
            if alive and not was:
                self._event("info", f"client {cid} connected")
            elif was and not alive:
                self._event("warning", f"client {cid} lost")

    def on_coord(self, st: dict[str, Any] | None, error: str) -> None:
        with self._lock:
            if st is None:
                if error and error != self.coord_error:
                    self._event("error", f"coordinator: {error}")
                self.coord_error = error
                return
            if self.coord_error:
                self._event("info", "coordinator answers again")
            self.coord, self.coord_error = st, ""
            self._follow_runs(st)
            self._first_coord = False

    # -- what the viewers read ------------------------------------------------------------
    def take_events(self) -> list[WatchLine]:
        """Events since the last call (for a viewer that forwards them, e.g. Foxglove's log)."""
        with self._lock:
            out, self._new = self._new, []
            return out

    def snapshot(self) -> dict[str, Any]:
        """Everything the console page shows, JSON-able."""
        with self._lock:
            st = self.coord or {}
            run = st.get("run")
            runs = [{**_brief(r), **run_verdict(r, self.statuses, self.alive)} for r in st.get("recent_runs") or []]
            if run is not None and not any(r["number"] == run["number"] for r in runs):
                runs.append({**_brief(run), **self._current_verdict(run)})
            clients = {}
            for cid, c in (st.get("clients") or {}).items():
                clients[cid] = {**c, "status": self.statuses.get(cid) or c.get("status")}
            for cid, s in self.statuses.items():
                clients.setdefault(cid, {"state": "connected" if cid in self.alive else "lost",
                                         "device": s.get("device"), "status": s})
            return {"session": st.get("session"), "t_ns": self.clock(), "coordinator_error": self.coord_error,
                    "run": None if run is None else {**_brief(run), **self._current_verdict(run)},
                    "runs": runs, "clients": clients,
                    "events": [e.to_dict() for e in self.events]}

    def current_verdict(self) -> dict[str, Any] | None:
        with self._lock:
            run = (self.coord or {}).get("run")
            return None if run is None else self._current_verdict(run)

    # -- helpers (lock held) --------------------------------------------------------------
    def _current_verdict(self, run: dict[str, Any]) -> dict[str, Any]:
        run = {**run, "clients": {c: {**e, "_base": self._bases.get(c, {})} for c, e in run.get("clients", {}).items()}}
        return run_verdict(run, self.statuses, self.alive)

    def _event(self, level: str, text: str) -> None:
        e = WatchLine(self.clock(), level, text)
        self.events.append(e)
        self._new.append(e)

    def _follow_runs(self, st: dict[str, Any]) -> None:
        run = st.get("run")
        for r in [*(st.get("recent_runs") or []), *([run] if run else [])]:
            for n in r.get("notes") or []:
                key = (r["number"], n.get("t_ns"), n.get("text"))
                if key not in self._notes_seen:
                    self._notes_seen.add(key)
                    if not self._first_coord:
                        self._event("info", f"note on run {r['number']}: {n.get('text')}")
        run_key = (run["number"], run["state"]) if run else None
        if run_key != self._run_key:
            self._run_changed(run, st)
            self._run_key = run_key
        if run is not None and run.get("state") == "running":
            for reason in self._current_verdict(run)["reasons"]:
                if reason not in self._warned:
                    self._warned.add(reason)
                    self._event("warning", f"run {run['number']}: {reason}")

    def _run_changed(self, run: dict[str, Any] | None, st: dict[str, Any]) -> None:
        if run is not None:
            if self._run_key is None or self._run_key[0] != run["number"]:
                self._bases = {c: {"dropped": s.get("dropped") or 0, "parse_errors": s.get("parse_errors") or 0}
                               for c, s in self.statuses.items()}
                self._warned = set()
            name = f" {run['name']!r}" if run.get("name") else ""
            self._event("info", f"run {run['number']}{name} {run['state']}")
            return
        if self._run_key is None:
            return
        number = self._run_key[0]
        done = next((r for r in st.get("recent_runs") or [] if r["number"] == number), None)
        if done is None:
            self._event("info", f"run {number} ended")
            return
        v = run_verdict(done)
        level = "info" if v["verdict"] == COMPLETE else "warning"
        self._event(level, f"run {number} {done['state']}: {v['verdict']}"
                    + (": " + "; ".join(v["reasons"]) if v["reasons"] else ""))


def _brief(run: dict[str, Any]) -> dict[str, Any]:
    clients = {}
    for cid, e in (run.get("clients") or {}).items():
        clients[cid] = {k: e.get(k) for k in ("prepared", "started", "closed", "reason", "error", "dropped",
                                              "parse_errors") if k in e}
        if "counts" in e:
            clients[cid]["samples"] = sum(c.get("count", 0) for c in (e["counts"] or {}).values())
    return {"number": run["number"], "name": run.get("name", ""), "state": run.get("state"),
            "scheduled_start_ns": run.get("scheduled_start_ns"), "scheduled_stop_ns": run.get("scheduled_stop_ns"),
            "notes": run.get("notes") or [], "clients": clients}
