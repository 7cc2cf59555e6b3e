"""The coordinator's notes and markers: into the manifest at once, and on to the run's clients.

A note is answered as soon as it is in the manifest; a one-thread pool delivers it to
the clients, which write it into both their files, and a run stop waits for the notes
sent so far. A mixin of :class:`acq_server.coordinator.Coordinator`, whose
``__init__`` sets the state used here.
"""

from __future__ import annotations

import logging
from typing import Any

from acq_common import messages
from acq_common.errors import CoordinatorError
from acq_common.experiment import check_note_kind

from .coordinator_state import CoordinatorState

log = logging.getLogger("handle.coordinator")


class RunNotes(CoordinatorState):
    """Notes and markers of :class:`~acq_server.coordinator.Coordinator`."""

    def note(self, text: str, kind: str = "note", *, wait: bool = True) -> dict[str, Any]:
        """Annotate the current run, stamped now on this clock; with no run in progress it is
        refused (a note meant for a run must not land silently on the previous one).

        ``kind`` is ``"note"`` (free text) or ``"marker"`` (a label, e.g. from the
        protocol's marker dictionary). During a run the note also goes to every
        client of the run, which writes it into both its files at this instant
        converted to its own clock; the manifest's note then says, per client,
        ``delivered: "ok"`` or why not. ``wait=False`` returns before the clients
        have it (the operator command does; a run stop waits for it).
        """
        messages.check_text(text, "note")
        kind = check_note_kind(kind)
        t_ns = self.clock()
        with self._doc_lock:
            run = current = self.session.current_run()
            if run is None:
                last = f" (the last was run {self.session.runs[-1]['number']}, stopped)" if self.session.runs else ""
                raise CoordinatorError(f"no run in progress{last}: a note annotates the current run; "
                                       "start one with 'handle run start'")
            entry = self.session.note(text, run)
            entry.update(t_ns=t_ns, kind=kind)
            self._save()
        if current is not None:
            ids = [c for c, e in current["clients"].items() if e.get("prepared")]
            job = self._note_pool.submit(self._deliver_note, current, entry, ids)
            with self._doc_lock:
                self._notes_pending = [f for f in self._notes_pending if not f.done()] + [job]
            if wait:
                job.result()
        return {"session": self.session.name, "run": run["number"] if run else None, **entry}

    def _deliver_note(self, run: dict[str, Any], entry: dict[str, Any], ids: list[str]) -> None:
        alive = set(self.registry.alive())
        res = self._fan_out([c for c in ids if c in alive], "note", session=self.session.name, run=run["number"],
                            t_ns=entry["t_ns"], kind=entry["kind"], text=entry["text"])
        with self._doc_lock:
            entry["delivered"] = {c: "ok" if c in res and res[c]["ok"] else
                                  (res[c].get("error", "") if c in res else "client not connected") for c in sorted(ids)}
            self._save()

    def _flush_notes(self, timeout: float = 10.0) -> None:
        """Wait until the notes sent so far have reached the clients (before their files close)."""
        with self._doc_lock:
            jobs, self._notes_pending = self._notes_pending, []
        for job in jobs:
            try:
                job.result(timeout=timeout)
            except Exception as exc:  # a note that could not be delivered is in the manifest already
                log.warning("note not delivered: %s", exc)

    def marker(self, label: str) -> dict[str, Any]:
        """A marker (a short label) on the current run, stamped now."""
        return self.note(messages.check_name(label, "marker"), kind="marker")
