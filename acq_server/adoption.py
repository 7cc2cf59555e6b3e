"""The coordinator's registry events: clients' statuses and presence into the manifest, and adoption.

A restarted coordinator learns from the clients' status which session and run they are
recording and adopts it, so that run can still be stopped. A mixin of
:class:`acq_server.coordinator.Coordinator`, whose ``__init__`` sets the state used here.
"""

from __future__ import annotations

import logging
from typing import Any

from acq_common import protocol as P

from .coordinator_state import CoordinatorState
from .session import Session

log = logging.getLogger("handle.coordinator")
ACTIVE = (P.PREPARED, P.RECORDING, P.STOPPING)


class RunAdoption(CoordinatorState):
    """The registry's callbacks of :class:`~acq_server.coordinator.Coordinator`."""

    def _on_status(self, cid: str, status: dict[str, Any]) -> None:
        self.audit.client_status(cid, status)
        with self._doc_lock:
            changed = self.session.see_client(cid, status)
            run = status.get("run")
            if run is not None and status.get("state") in ACTIVE:
                changed |= self._adopt(cid, run)
            if changed:
                self._save()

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
            self.session = Session.open(self.data_dir, sess)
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
