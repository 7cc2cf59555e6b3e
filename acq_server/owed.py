"""What each client still owes a run: a stop (or abort) it did not acknowledge, delivered when it is back.

A stop sent while a client's link is cut gets no reply; the client goes on recording.
The coordinator keeps the stop in the run's record (``owed``) and, as soon as that
client's status shows it still recording the run (its link mended, or this coordinator
restarted on the session), sends it again at the run's stop instant: the client closes at
that instant, names the samples it wrote past it (``stop_late_ns``), and the run's record
says when the stop was delivered and how late (``stop_delivered``). A mixin of
:class:`acq_server.coordinator.Coordinator`, whose ``__init__`` sets the state used here.
"""

from __future__ import annotations

import logging
from concurrent.futures import Future, ThreadPoolExecutor, wait
from typing import Any

from acq_common import messages
from acq_common.cli import clock_time
from formats.coverage import COMPLETE, INCOMPLETE

from .coordinator_state import CoordinatorState
from .run_results import actual_times, client_result, coverage

log = logging.getLogger("handle.coordinator")
ACTIVE = (messages.PREPARED, messages.RECORDING, messages.STOPPING)
RECENT_OWED = 20  # the runs whose owed stops a client's status may settle (the newest)
OWED_CLOSE_WAIT_S = 10.0  # a delivered stop's files: the client's stop wait (3 s) and its status, with room
OWED_NOTE = ("; the stop is owed: it is delivered, at the run's stop instant, as soon as the client is "
             "reachable again (the run's record then says how late)")


class OwedStops(CoordinatorState):
    """Owed stops of :class:`~acq_server.coordinator.Coordinator`."""

    def _init_owed(self) -> None:
        self._owed_pool = ThreadPoolExecutor(max_workers=2, thread_name_prefix="coord-owed")
        self._delivering: dict[str, Future] = {}

    def _close_owed(self) -> None:
        self._owed_pool.shutdown(wait=False, cancel_futures=True)

    @staticmethod
    def _owe(entry: dict[str, Any], op: str, at_ns: int, now_ns: int) -> None:
        """Mark a client's run entry as owing ``op`` (not acknowledged), at ``at_ns``."""
        entry["owed"] = {"op": op, "at_ns": at_ns, "since_ns": now_ns}
        if OWED_NOTE not in entry.get("error", ""):
            entry["error"] = (entry.get("error") or f"no reply to {op!r}") + OWED_NOTE

    def _check_owed(self, cid: str, status: dict[str, Any]) -> None:
        """From a client's status (manifest lock held): a run it records that this session has
        ended gets its stop (an abort, for a run that failed to start); a closed run whose
        results are owed gets them."""
        rec = status.get("run")
        sess = self.session.name
        recording = None
        if rec is not None and status.get("state") in ACTIVE and rec.get("session") == sess:
            recording = rec.get("run")
            if isinstance(recording, int) and self.session.has_run(recording):
                run = self.session.run(recording)
                if run["state"] == "stopped" and rec.get("stop_ns") is None:
                    self._deliver_later(cid, recording, "stop", run.get("scheduled_stop_ns") or self.clock())
                elif run["state"] == "failed":
                    self._deliver_later(cid, recording, "abort", self.clock())
        last = status.get("last_run")
        busy = cid in self._delivering and not self._delivering[cid].done()
        for run in self.session.runs[-RECENT_OWED:]:
            entry = run["clients"].get(cid) or {}
            if "owed" not in entry or run["state"] != "stopped" or run["number"] == recording or busy:
                continue
            # the stop arrived but its reply did not, or the files closed otherwise (aborted, or cut
            # by a crash: the client is back without the run open); nothing is left to deliver
            mine = last if last and last.get("session") == sess and last.get("run") == run["number"] else None
            self._settle(cid, run, {"ok": True}, mine, None)
            if mine is None:
                entry["error"] = ("the client came back without the run open: its files were closed otherwise "
                                  "(a crash or restart; handle collect says how they ended)")
                entry["coverage"] = coverage(run, entry, None)
            self._save()

    def _deliver_later(self, cid: str, number: int, op: str, at_ns: int) -> None:
        if cid in self._delivering and not self._delivering[cid].done():
            return
        self._delivering[cid] = self._owed_pool.submit(self._deliver, cid, number, op, at_ns)

    def _deliver(self, cid: str, number: int, op: str, at_ns: int) -> None:
        sess = self.session.name
        log.warning("%s is back recording run %d, which is over: sending its %s (at %s)", cid, number, op,
                    clock_time(at_ns))
        fields = {"at_ns": at_ns} if op == "stop" else {"reason": "the run failed to start on this client"}
        try:
            res = self._fan_out([cid], op, session=sess, run=number, **fields)[cid]
            delivered = self.clock()
            if not res["ok"]:
                log.warning("%s: the owed %s of run %d failed: %s (tried again at its next status)", cid, op,
                            number, res.get("error"))
                return
            closed = self._wait_closed([cid], sess, number, OWED_CLOSE_WAIT_S).get(cid)
            with self._doc_lock:
                if self.session.name == sess and self.session.has_run(number):
                    run = self.session.run(number)
                    self._settle(cid, run, res, closed, delivered if op == "stop" else None, at_ns)
                    self._save()
        except Exception:  # a delivery must never end the coordinator's pool
            log.exception("%s: the owed %s of run %d", cid, op, number)

    def _settle(self, cid: str, run: dict[str, Any], reply: dict[str, Any], last: dict | None,
                delivered_ns: int | None, at_ns: int | None = None) -> None:
        """A client's results into a run that had ended without them (manifest lock held)."""
        entry = run["clients"].setdefault(cid, {})
        owed = entry.pop("owed", None)
        if last is not None:
            entry.pop("error", None)
        entry.update(client_result(self.registry.get(cid), reply, last))
        if delivered_ns is not None:
            late = delivered_ns - (at_ns if at_ns is not None else (owed or {}).get("at_ns", delivered_ns))
            entry["stop_delivered"] = {"t_ns": delivered_ns, "late_ns": max(0, late),
                                       **({"client_late_ns": reply["late_ns"]} if reply.get("late_ns") else {})}
            log.warning("run %d: %s took its stop %.3f s late (delivered at %s); samples after the stop "
                        "instant are named in its files", run["number"], cid, max(0, late) / 1e9,
                        clock_time(delivered_ns))
        if run["state"] == "stopped":
            entry["coverage"] = coverage(run, entry, last)
            actual_times(run)
            ids = list(run["clients"])
            run["coverage"] = INCOMPLETE if any((run["clients"][c].get("coverage") or {}).get("verdict") != COMPLETE
                                                for c in ids) or not ids else COMPLETE

    def _deliver_owed_now(self, number: int, timeout: float) -> list[str]:
        """The owed stops of run ``number`` to the clients recording it now, waited for; their ids."""
        sess = self.session.name
        ids = self._recording(sess, number)
        with self._doc_lock:
            run = self.session.run(number)
            at_ns = run.get("scheduled_stop_ns") or self.clock()
            for c in ids:
                self._deliver_later(c, number, "stop" if run["state"] == "stopped" else "abort", at_ns)
            futures = [self._delivering[c] for c in ids if c in self._delivering]
        wait(futures, timeout)
        return ids

    def _stop_ended(self, number: int) -> dict[str, Any]:
        """``run stop`` of a run that is over here but still recorded on some client: its owed stops."""
        ids = self._deliver_owed_now(number, self.timeout + OWED_CLOSE_WAIT_S)
        with self._doc_lock:
            run = self.session.run(number)
            log.info("run %d: owed stops delivered to %s", number, ", ".join(ids))
            return {"session": self.session.name, "run": number, "at_ns": run.get("scheduled_stop_ns") or self.clock(),
                    "coverage": run.get("coverage"), "clients": {c: run["clients"].get(c, {}) for c in ids}}

    def _await_deliveries(self, timeout: float) -> None:
        """Let the deliveries under way finish (a run start would find those clients busy)."""
        pending = [f for f in list(self._delivering.values()) if not f.done()]
        if pending:
            wait(pending, timeout)

    def _ended_recorders(self) -> dict[int, list[str]]:
        """Runs of this session that are over but that some client still records."""
        out: dict[int, list[str]] = {}
        for c, e in self.registry.snapshot().items():
            rec = (e["status"] or {}).get("run")
            if e["alive"] and rec and rec.get("session") == self.session.name and isinstance(rec.get("run"), int) \
                    and self.session.has_run(rec["run"]) and self.session.run(rec["run"])["state"] in ("stopped", "failed"):
                out.setdefault(rec["run"], []).append(c)
        return out

