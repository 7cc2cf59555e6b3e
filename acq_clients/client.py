"""The acquisition client runtime: one device, one Zenoh session, local recordings.

Threads, and why (each thread's code is a mixin in a module of its own):

- *acquisition* owns the device: it reads frames and hands them to a queue
  that never blocks (a stalled disk must not stall the device;
  :mod:`acq_clients.acquisition`);
- *writer* owns the run's files: it drains the queue, cuts the scheduled
  window and writes both files, and closes them when the stop time passed
  (:mod:`acq_clients.writing`);
- *clock* probes the coordinator's time service (4-timestamp bursts) and
  writes offset and NTP records into the files (:mod:`acq_clients.clock_keeping`);
- *status* publishes the status (~1 Hz and on every change) and decimated
  live samples (:mod:`acq_clients.publishing`).

Commands arrive on the client's command queryable (see
:mod:`acq_common.messages`); every one is answered. The coordinator collects the
files through the file queryable (:mod:`acq_clients.file_service`). The client is the source
of truth for its files: losing the coordinator never stops a recording, and
the status it publishes lets a restarted coordinator learn where it stands.
"""

from __future__ import annotations

import logging
import os
import queue
import threading
import time
from collections import deque
from typing import Any

from acq_common import messages
from acq_common.cli import clock_time
from acq_common.errors import RecorderError
from acq_common.experiment import check_note_kind, check_run_meta
from acq_common.folders import run_dir
from acq_common.priority import raise_priority, starting_at_priority
from acq_common.zenoh_config import explain_refusal
from formats.camera.frames import header_for
from formats.frames import Frame
from formats.meta import Event

from .acquisition import AcquisitionThread
from .client_options import ClientOptions
from .clock_keeping import ClockKeeping
from .clocksync import OffsetEstimate
from .devices.base import Device, DeviceState
from .file_service import FileService
from .ntpstatus import preload as preload_ntp
from .publishing import StatusPublishing
from .recorder import RunRecorder, RunSummary, jsonable, preload_writers
from .reserve import room_for_a_run, size_text
from .shutdown import SESSION_CLOSE_WAIT_S, THREAD_JOIN_S, release_session
from .writing import WRITE_MIN_FRAMES, WriterThread, _group

log = logging.getLogger("handle.client")

PREPARE_STREAM_WAIT_S = 3.5  # a prepare answers once the device streams, or after this long (the
# coordinator's prepare deadline is 5 s: its reply still comes in time)


SIGNAL_POLL_S = 0.2  # the main thread looks at its stop this often (see _declare_and_run)
_command_thread = threading.local()  # ``raised``: this command thread asked for the reading priority


class AcqClient(AcquisitionThread, WriterThread, ClockKeeping, StatusPublishing, FileService):
    """A device client. ``serve(stop_event)`` runs it until the event is set.

    Each thread's code is a mixin of its own module (:mod:`.acquisition`, :mod:`.writing`,
    :mod:`.clock_keeping`, :mod:`.publishing`, :mod:`.file_service`); the state they share
    is set here, and the run lifecycle and the command queryable are here too."""

    def __init__(self, device: Device, options: ClientOptions) -> None:
        self.dev = device
        self.opt = options
        self.id = options.client_id
        self.keys = messages.Keys(options.zenoh.prefix)
        self.clock = options.clock
        self._lock = threading.RLock()  # guards the recorder and run state
        # The scheduled instants alone (no I/O under it): a start or stop takes only this, never waiting
        # behind a writer, status or clock thread that holds the lock above. Those run at an ordinary
        # priority, below the command thread's, and a loaded machine may leave a holder unrun for long
        # (docs/results/bench_coordinator.md).
        self._schedule_lock = threading.Lock()
        self._queue: queue.SimpleQueue[list[Frame]] = queue.SimpleQueue()
        self._events: queue.SimpleQueue[dict[str, Any]] = queue.SimpleQueue()  # device outages, for the writer
        self._writer_wake = threading.Event()  # a batch to write, a new run or stop, or quit
        self._wake_frames = WRITE_MIN_FRAMES  # frames waiting that wake the writer (set at a prepare)
        self._produced = 0  # frames queued (acquisition thread only)
        self._newest_ns = 0  # the latest sample instant read (acquisition thread only)
        self._caught_up_ns = 0  # when the last read that found nothing began (acquisition thread only)
        self._consumed = 0  # frames taken (writer thread only)
        self._backlog_dropped = 0
        self._want_streaming = threading.Event()
        self._acq_wake = threading.Event()  # the acquisition thread has something to do: start, stop, quit
        self._streaming = threading.Event()  # the device took its start command
        self._dev_ready = threading.Event()
        self._stop = threading.Event()
        self._status_now = threading.Event()
        self._probe_now = threading.Event()
        self._probe_phase = "run"
        self._stop_clock_written = False
        self.recorder: RunRecorder | None = None
        self.last_run: RunSummary | None = None
        self.error = ""
        self.estimate: OffsetEstimate | None = None
        self._recent_delays: deque[tuple[int, int]] = deque()  # (t_ns, delay_ns) of the last minute's probes
        self.clock_jumps = 0  # estimates refused during the current or last run
        self.clock_warning = ""
        self.clock_slew: dict[str, Any] | None = None  # the kernel slews the clock beyond SLEW_WARN_PPM
        self._known_warned = False
        self.received: dict[str, int] = {}
        self._rates: dict[str, float] = {}
        # live samples: one per slot of device time and stream (acq_clients/publishing.py)
        self._live_pending: dict[str, deque[Frame]] = {}
        self._live_noted: dict[str, int] = {}
        self._live_period_ns = round(1e9 / options.live_hz) if options.live_hz > 0 else 0
        self._live_wake = threading.Event()  # a stream's newest sample begins a slot not sent yet
        self._run_base: tuple[int, int, dict[str, int]] = (0, 0, {})  # device dropped/parse_errors/rejected at prepare
        self._sha_cache: dict[str, tuple[int, int, str]] = {}
        self._closed_cache: dict[str, tuple[int, int, str]] = {}
        self.zsession = None
        self.connected = threading.Event()
        self.released = True  # the Zenoh session was closed in time at the end of serve()
        self._since = time.monotonic()  # when the session opened (or the coordinator came back)
        self._coord_up: bool | None = None  # the session reaches the coordinator's router (status thread)
        self._coord_lost_at: float | None = None
        self._coord_up_since: float | None = None  # since when the session reaches the coordinator
        self._status_seq = 0  # statuses published (status thread)
        preload_writers()
        preload_ntp()

    # -- main ------------------------------------------------------------------
    def serve(self, stop: threading.Event | None = None, session=None) -> None:
        """Run until ``stop`` is set; a recording in progress is closed as aborted.

        ``session``: an open Zenoh session to serve on (left open) instead of one of its own
        from the options. Several clients of one process may share a session: each still
        declares its own liveliness token, queryables and publishers under its own id. The
        lab's access control knows a session by its login, though, so clients sharing one
        act under one identity: only for clients without credentials of their own (the
        coordinator benchmark hosts hundreds of clients this way, see docs/coordinator.md).
        """
        stop = stop or threading.Event()
        threads = [threading.Thread(target=f, name=f"{self.id}-{n}", daemon=True)
                   for n, f in (("acq", self._acquire), ("writer", self._write_loop))]
        for t in threads:
            t.start()
        own = session is None
        entities: list[Any] = []
        try:
            self.zsession = session if not own else self._connect(stop)
            if self.zsession is not None:
                self._declare_and_run(stop, entities)
        finally:
            # The files first: a session's close waits for its links, and a silent one held it for 10 s.
            self._shutdown(threads)
            self.released = release_session(self.zsession if own else None, entities, SESSION_CLOSE_WAIT_S)

    def _connect(self, stop: threading.Event):
        import zenoh

        settings = self.opt.zenoh
        conf = settings.client_config(wait=False)
        conf.insert_json5("connect/timeout_ms", "3000")  # retried here, so that a stop request is honoured
        warned = 0.0
        while not stop.is_set():
            try:
                return _open_session(conf, self.id, self.opt.read_priority)
            except zenoh.ZError as exc:
                if time.monotonic() - warned > 10:
                    log.warning("%s: cannot reach the coordinator at %s (retrying): %s", self.id, settings.where(),
                                explain_refusal(settings.connect or [messages.DEFAULT_CONNECT], exc))
                    warned = time.monotonic()
                stop.wait(0.5)
        return None

    def _declare_and_run(self, stop: threading.Event, entities: list[Any]) -> None:
        import zenoh

        s = self.zsession
        assert s is not None, "serve declares only on an open session"
        entities.append(s.liveliness().declare_token(self.keys.client(self.id)))
        entities.append(s.declare_queryable(self.keys.client_cmd(self.id), self._on_command))
        entities.append(s.declare_queryable(self.keys.client_files(self.id), self._on_files))
        self._status_pub = s.declare_publisher(
            self.keys.client_status(self.id), congestion_control=zenoh.CongestionControl.BLOCK)
        entities.append(self._status_pub)
        self._live_pubs: dict[str, Any] = {}
        self._since = time.monotonic()
        self.connected.set()
        workers = [threading.Thread(target=f, name=f"{self.id}-{n}", daemon=True)
                   for n, f in (("clock", self._clock_loop), ("status", self._status_loop))]
        for t in workers:
            t.start()
        log.info("%s: connected, device %s", self.id, self.dev.device)
        try:
            # Woken at least every SIGNAL_POLL_S: a signal taken by another thread (Zenoh's) only sets a
            # flag, and a main thread blocked without a timeout would never run its handler.
            while not stop.wait(SIGNAL_POLL_S):
                pass
        finally:
            self._halt()
            self._probe_now.set()
            # the clock and status threads are not waited for: one may be blocked on a silent link
            entities.extend(self._live_pubs.values())

    def _halt(self) -> None:
        """Stop every thread, waking those that wait long."""
        self._stop.set()
        self._acq_wake.set()
        self._status_now.set()
        self._writer_wake.set()

    def _shutdown(self, threads: list[threading.Thread]) -> None:
        """Stop the threads (waiting THREAD_JOIN_S at most in all) and close the run's files as aborted."""
        self._halt()
        deadline = time.monotonic() + THREAD_JOIN_S
        for t in threads:
            t.join(timeout=max(0.0, deadline - time.monotonic()))
        with self._lock:
            if self.recorder is not None:
                # what was still queued, and what the device held for its clock's warm-up
                self.recorder.write_blocks(_group(self._drain() + self.dev.release_held()))
                self._finish_run("aborted", "client shut down during the run")
        self.dev.close()

    # -- run lifecycle (under self._lock) ----------------------------------------
    def _prepare(self, session: str, run: int, name: str, meta: dict[str, Any] | None = None) -> dict[str, Any]:
        rec = self.recorder
        if rec is not None:
            s = rec.summary
            if (s.session, s.run) == (session, run):
                return {"already": True, "files": s.files}
            raise messages.ProtocolError(f"busy with {s.session} run {s.run}; stop it first (handle run stop)")
        self._check_room()
        if not self._dev_ready.wait(3.0) or not self._device_back(2.0 * self.dev.retry_interval_s):
            raise RecorderError(f"device {self.dev.device} is not connected: {self.dev.stats.last_error or self.error}")
        header = header_for(
            device=self.dev.device, streams=list(self.dev.streams), client_id=self.id,
            session_id=session, run_id=run_dir(run), device_info=dict(self.dev.info),
            config=jsonable({**self.dev.describe(), "run_name": name, **({"experiment": meta} if meta else {})}),
        )
        self.recorder = RunRecorder(self.opt.data_dir, header, run=run, name=name, clock=self.clock,
                                    rates=self.dev.nominal_rates())
        self._stop_clock_written = False
        self._run_base = (self.dev.stats.dropped + self._backlog_dropped, self.dev.stats.parse_errors,
                          dict(self.dev.stats.rejected))
        self._take_events()  # an unplug and replug while idle is no outage of this run
        rate = sum(self.dev.nominal_rates().values())
        self._wake_frames = max(WRITE_MIN_FRAMES, int(rate * self.opt.write_interval_s))
        self._writer_wake.set()
        self.error = ""
        self.clock_jumps, self.clock_warning = 0, ""
        self._want_streaming.set()
        self._acq_wake.set()
        self._request_probe("prepare")
        rec = self.recorder
        streaming = self._await_streaming(PREPARE_STREAM_WAIT_S)
        if not streaming:
            log.warning("%s: device not streaming %.1f s after the prepare; its first samples may come "
                        "after the run's start", self.id, PREPARE_STREAM_WAIT_S)
        log.info("%s: prepared %s run %d", self.id, session, run)
        return {"files": rec.summary.files, "streaming": streaming}

    def _check_room(self) -> None:
        """Refuse a run that a full (or nearly full) disk could not record, naming the space free."""
        try:
            os.makedirs(self.opt.data_dir, exist_ok=True)
            free, need = room_for_a_run(self.opt.data_dir, self.id)
        except OSError as exc:
            raise RecorderError(f"the data folder cannot be used: {exc.strerror}") from exc
        if free < need:
            raise RecorderError(f"disk full: {size_text(free)} free on the client's data disk, a run needs {size_text(need)} "
                                "at least (its reserve for closing the files, and as much for its first samples); "
                                "free some space there, or restart the client with --data on another disk")

    def _await_streaming(self, timeout: float) -> bool:
        """Until the device streams (``timeout`` at most), the lock released meanwhile.

        So a prepare answers once its device's start is done: the coordinator schedules the
        run's start after every client's, not while hundreds of devices are still starting
        (their samples are kept from the first one either way)."""
        if self.dev.state == DeviceState.STREAMING:
            return True
        self._lock.release()
        try:
            return self._streaming.wait(timeout)
        finally:
            self._lock.acquire()

    def _device_back(self, timeout: float) -> bool:
        """The device is open (a device just plugged back in gets ``timeout`` to be reopened)."""
        deadline = time.monotonic() + timeout
        while self.dev.state in (DeviceState.CLOSED, DeviceState.LOST):
            if time.monotonic() >= deadline:
                return False
            self._lock.release()  # the acquisition thread reopens it meanwhile; commands wait
            try:
                time.sleep(0.05)
            finally:
                self._lock.acquire()
        return True

    def _schedule(self, which: str, session: str, run: int, at_ns: int) -> dict[str, Any]:
        rec = self.recorder
        last = self.last_run
        if rec is None or (rec.summary.session, rec.summary.run) != (session, run):
            if which == "stop" and last and (last.session, last.run) == (session, run):
                return {"already": True, "run": last.to_dict()}
            raise messages.ProtocolError(f"{session} run {run} is not prepared on {self.id}")
        client_ns = self._to_client(at_ns)
        if which == "start":
            rec.schedule_start(client_ns, at_ns)
            self.dev.run_starts(client_ns)  # a camera encoding H.264 starts the run with a key frame
        else:
            if rec.start_client_ns is None:
                rec.schedule_start(client_ns, at_ns)  # stop before start: an empty run
            rec.schedule_stop(client_ns, at_ns)
            self._request_probe("stop")
            self._writer_wake.set()  # the writer reckons its wait with the stop time
        # A start taken after its instant still cuts there (the recorder holds the last START_HOLD_NS
        # of samples); a stop taken after its instant leaves in the files what was written
        # meanwhile. Either way the reply says how late it came, so that the operator sees it.
        late_ns = max(0, self.clock() - client_ns)
        log.info("%s: %s at %s coordinator time, %s on this clock%s", self.id, which, clock_time(at_ns),
                 clock_time(client_ns), f" (taken {late_ns / 1e9:.3f} s after it)" if late_ns else "")
        return {"client_ns": client_ns, "offset_ns": self.estimate.offset_ns if self.estimate else None,
                **({"late_ns": late_ns} if late_ns else {})}

    def _note(self, session: str, run: int, msg: dict[str, Any]) -> dict[str, Any]:
        """A note or marker of the coordinator, at its instant ``t_ns`` on the coordinator clock, into both files.

        The instant is converted to this client's clock with the latest offset
        estimate, as the start and stop are; the event's detail keeps the
        coordinator's instant and the estimate used.
        """
        t_coord = messages.check_int(msg.get("t_ns"), "t_ns", lo=0)
        kind = check_note_kind(msg.get("kind"))
        text = messages.check_text(msg.get("text"), "note")
        rec = self.recorder
        if rec is None or (rec.summary.session, rec.summary.run) != (session, run):
            raise messages.ProtocolError(f"{session} run {run} is not being recorded on {self.id}")
        est = self.estimate
        detail = {"coordinator_ns": t_coord, "offset_ns": est.offset_ns if est else None,
                  "error_ns": est.error_ns if est else None}
        event = Event(t_ns=self._to_client(t_coord), kind=kind, text=text, detail=detail)
        if not rec.add_event(event):
            raise RecorderError(f"{session} run {run}: the files are closed ({rec.summary.reason or rec.summary.closed})")
        return {"t_ns": event.t_ns}

    def _run_faults(self) -> tuple[int, dict[str, int]]:
        """The device's parse errors and rejected frames (by reason) since the run's prepare."""
        st, base = self.dev.stats, self._run_base
        rejected = {k: n - base[2].get(k, 0) for k, n in st.rejected.items() if n > base[2].get(k, 0)}
        return st.parse_errors - base[1], rejected

    def _finish_run(self, closed: str, reason: str) -> None:
        rec = self.recorder
        if rec is None:
            return
        if rec.open and self.estimate is not None and not self._stop_clock_written:
            rec.add_clock(self._offset_record(self.estimate, "stop"))
        dropped = self.dev.stats.dropped + self._backlog_dropped - self._run_base[0]
        errors, rejected = self._run_faults()
        summary = rec.close(closed=closed, reason=reason, dropped=dropped, parse_errors=errors, rejected=rejected)
        self.last_run = summary
        self.recorder = None
        self._want_streaming.clear()
        self._acq_wake.set()
        if summary.closed != "clean" and summary.closed != "aborted":
            self._set_error(summary.reason or summary.closed)
        log.info("%s: run %d closed (%s) %s", self.id, summary.run, summary.closed, summary.reason)
        self._status_now.set()

    def _reschedule(self) -> None:
        """A fresher offset estimate moves instants that have not passed yet."""
        with self._schedule_lock:
            self._reschedule_now()

    def _reschedule_now(self) -> None:
        rec = self.recorder
        if rec is None:
            return
        now = self.clock()
        if rec.summary.start_ns is not None and not rec.started(now):
            rec.start_client_ns = self._to_client(rec.summary.start_ns)
        if rec.summary.stop_ns is not None and rec.stop_client_ns is not None and now < rec.stop_client_ns:
            rec.stop_client_ns = self._to_client(rec.summary.stop_ns)

    def _to_client(self, coord_ns: int) -> int:
        return self.estimate.to_client(coord_ns) if self.estimate else coord_ns

    # -- command queryable -------------------------------------------------------
    def _on_command(self, query) -> None:
        if self.opt.read_priority and not getattr(_command_thread, "raised", False):
            # A run's commands are on the critical path of a scheduled start: the thread that
            # answers them runs at the reading thread's priority too.
            _command_thread.raised = True
            raise_priority(f"{self.id} commands", quiet=True)
        messages.serve(query, self._command, messages.CLIENT_OPS, log)

    def _command(self, msg: dict[str, Any]) -> bytes:
        op = msg["op"]
        if op == "ping":
            return messages.ok(id=self.id, t_ns=self.clock())
        if op == "state":
            return messages.ok(status=self.status())
        if op in ("start", "stop"):  # the critical path of a scheduled instant: not behind the client's lock
            session = messages.check_name(msg.get("session"), "session")
            run = messages.check_int(msg.get("run"), "run", lo=1, hi=999_999)
            with self._schedule_lock:
                out = self._schedule(op, session, run, messages.check_int(msg.get("at_ns"), "at_ns", lo=0))
            if op == "stop":  # not at a start: hundreds of statuses at once would delay the other clients' replies
                self._status_now.set()
            return messages.ok(id=self.id, state=self.state(), **out)
        with self._lock:
            if op == "abort":
                reason = messages.check_text(msg.get("reason", "aborted by the operator"), "reason", 200)
                rec = self.recorder
                if rec is not None and msg.get("run") is not None and (rec.summary.session, rec.summary.run) != (
                        messages.check_name(msg.get("session"), "session"), messages.check_int(msg.get("run"), "run", lo=1)):
                    return messages.ok(aborted=False)  # an abort of another run leaves this one alone
                self._finish_run("aborted", reason)
                return messages.ok(aborted=rec is not None)
            session = messages.check_name(msg.get("session"), "session")
            run = messages.check_int(msg.get("run"), "run", lo=1, hi=999_999)
            if op == "note":
                return messages.ok(id=self.id, **self._note(session, run, msg))
            name = msg.get("name") or ""
            if name:
                messages.check_name(name, "run name")
            out = self._prepare(session, run, name, check_run_meta(msg.get("meta")))
        self._status_now.set()
        return messages.ok(id=self.id, state=self.state(), **out)

    def _set_error(self, text: str) -> None:
        if text != self.error:
            log.error("%s: %s", self.id, text)
        self.error = text
        self._status_now.set()


def _open_session(conf, cid: str, at_priority: bool):
    """``zenoh.open``; with ``at_priority``, Zenoh's network threads (started by the first session of
    the process) run at the reading priority: they carry the commands' replies and the clock
    probes, which a busy machine must not hold back (docs/results/bench_coordinator.md)."""
    import zenoh

    if not at_priority:
        return zenoh.open(conf)
    with starting_at_priority(f"{cid} network"):
        return zenoh.open(conf)


__all__ = ["AcqClient"]
