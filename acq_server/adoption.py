"""The coordinator's registry events: clients' statuses and presence into the manifest, and adoption.

A restarted coordinator learns from the clients' status which session and run they are
recording and adopts it, so that run can still be stopped. A mixin of
:class:`acq_server.coordinator.Coordinator`, whose ``__init__`` sets the state used here.
"""

from __future__ import annotations

import logging
import os
import shutil
import time
from typing import Any

from acq_common import messages
from formats.coverage import COMPLETE, INCOMPLETE

from .audit import AUDIT_FILE
from .coordinator_state import CoordinatorState
from .run_results import closed_run, coverage
from .session import SessionManifest

log = logging.getLogger("handle.coordinator")
ACTIVE = (messages.PREPARED, messages.RECORDING, messages.STOPPING)
# A restarted coordinator waits this long for the statuses of an unfinished run's clients before
# it ends that run as closed while it was down (a client publishes its status every second).
INHERITED_WAIT_S = 3.0


class RunAdoption(CoordinatorState):
    """The registry's callbacks of :class:`~acq_server.coordinator.Coordinator`."""

    def _on_status(self, cid: str, status: dict[str, Any]) -> None:
        self.audit.client_status(cid, status)
        with self._doc_lock:
            run = status.get("run")
            changed = False
            if run is not None and status.get("state") in ACTIVE:
                changed |= self._adopt(cid, run)
            changed |= self.session.see_client(cid, status)
            if changed:
                self._save()
            self._check_owed(cid, status)

    def _on_presence(self, cid: str, alive: bool) -> None:
        """Connections and losses of a run's clients go into the run's record."""
        with self._doc_lock:
            run = self.session.current_run()
            if run is None or cid not in run["clients"]:
                return
            run["clients"][cid].setdefault("events", []).append(
                {"t_ns": self.clock(), "event": "connected" if alive else "lost"})
            self._save()

    def _adopt(self, cid: str, run: dict[str, Any]) -> bool:
        """A client records a run this coordinator did not start (it was restarted): take it over."""
        sess, number = run["session"], run["run"]
        if sess != self.session.name:
            if self.session.runs or self._busy():
                return False
            log.warning("adopting session %s from client %s", sess, cid)
            abandoned, self.session = self.session, SessionManifest.open(self.data_dir, sess)
            os.makedirs(self.session.folder, exist_ok=True)
            self.audit.move_to(os.path.join(self.session.folder, AUDIT_FILE))
            self.session.doc["audit"] = AUDIT_FILE
            _remove_if_empty(abandoned)
            self._init_inherited()
        if not self.session.has_run(number):
            if self.session.current_run() is not None:
                return False
            log.warning("adopting run %d of session %s from client %s", number, sess, cid)
            r = self.session.new_run(number, run.get("name", ""))
            r["state"] = "running"
            r["adopted"] = True
            r["scheduled_start_ns"] = run.get("start_ns")
        r = self.session.run(number)
        if r["state"] not in ("prepared", "running"):
            return False
        if cid in r["clients"]:
            return False
        r["clients"][cid] = {"prepared": True, "adopted": True}
        return True

    def _busy(self) -> bool:
        return self.session.current_run() is not None

    # -- runs left open by a coordinator that ended ----------------------------------------
    def _init_inherited(self) -> None:
        """The session's runs that were open when its coordinator ended: open still only if a client says so."""
        self._inherited = {r["number"] for r in self.session.runs if r["state"] in ("prepared", "running")}
        self._inherited_since = time.monotonic()

    def _settle_inherited(self, wait: bool = False) -> None:
        """End each inherited run that no connected client records: it closed while the coordinator was
        down. Decided once every client of the run has sent a status, or INHERITED_WAIT_S after the
        start (``wait``: for that long at most)."""
        if not self._inherited:
            return
        if wait:
            left = INHERITED_WAIT_S - (time.monotonic() - self._inherited_since)
            if left > 0:
                self.registry.wait(lambda _: self._inherited_decidable(), left)
        with self._doc_lock:
            for number in sorted(self._inherited):
                if self._inherited_decidable(number):
                    self._end_inherited(number)

    def _inherited_decidable(self, number: int | None = None) -> bool:
        timed_out = time.monotonic() - self._inherited_since >= INHERITED_WAIT_S
        for n in [number] if number is not None else list(self._inherited):
            if not self.session.has_run(n):
                continue
            run = self.session.run(n)
            heard = all((e := self.registry.get(c)) is not None and e.alive and e.status for c in run["clients"])
            if not (heard or timed_out) and not self._recording(self.session.name, n):
                return False
        return True

    def _end_inherited(self, number: int) -> None:
        self._inherited.discard(number)
        run = self.session.run(number)
        if run["state"] not in ("prepared", "running") or self._recording(self.session.name, number):
            return  # open on a client: it is the current run, stopped as any other
        log.warning("run %d was open when the coordinator ended and no client records it now: "
                    "it closed meanwhile; its results are those the clients report", number)
        stops = []
        for cid, entry in run["clients"].items():
            last = closed_run(self.registry.get(cid), self.session.name, number)
            if last is not None:
                entry.update({k: last[k] for k in ("closed", "reason", "counts", "files", "dropped", "parse_errors")
                              if k in last})
                stops.append(last.get("stop_ns"))
            else:
                entry["error"] = "files not reported closed (client not connected since the coordinator restarted)"
            entry["coverage"] = coverage(run, entry, last)
        run["state"] = "stopped"
        run["closed_while_coordinator_down"] = True
        if run.get("scheduled_stop_ns") is None and any(stops):
            run["scheduled_stop_ns"] = max(s for s in stops if s)
        run["coverage"] = INCOMPLETE if any(e["coverage"]["verdict"] != COMPLETE for e in run["clients"].values()) \
            or not run["clients"] else COMPLETE
        self._save()


def _remove_if_empty(session: SessionManifest) -> None:
    """A session folder this coordinator made and never used (no runs, no notes): removed."""
    if not session.created or session.runs or session.doc.get("notes"):
        return
    try:
        if set(os.listdir(session.folder)) <= {"session.json", "session.json.tmp"}:
            shutil.rmtree(session.folder)
    except OSError as exc:
        log.warning("the unused session folder %s stays: %s", session.folder, exc)
