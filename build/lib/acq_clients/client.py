"""The acquisition client runtime: one device, one Zenoh session, local recordings.

Threads, and why:

- *acquisition* owns the device: it reads frames and hands them to a queue
  that never blocks (a stalled disk must not stall the device);
- *writer* owns the run's files: it drains the queue, cuts the scheduled
  window and writes both files, and closes them when the stop time passed;
- *clock* probes the coordinator's time service (4-timestamp bursts) and
  writes offset and NTP records into the files;
- *status* publishes the status (~1 Hz and on every change) and decimated
  live samples.

Commands arrive on the client's command queryable (see
:mod:`acq_common.protocol`); every one is answered. The client is the source
of truth for its files: losing the coordinator never stops a recording, and
the status it publishes lets a restarted coordinator learn where it stands.
"""

from __future__ import annotations

import hashlib
import json
import logging
import os
import queue
import shutil
import threading
import time
from collections import deque
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

from acq_common import protocol as P
from acq_common.cli import clock_time
from acq_common.experiment import check_note_kind, check_run_meta
from acq_common.zenoh_config import ZenohSettings, explain_refusal
from formats.frames import Frame, FrameBlock
from formats.meta import ClockRecord, Event, Header

from .clocksync import ClockSyncError, OffsetEstimate, probe_burst
from .ntpstatus import ntp_status, preload as preload_ntp
from .devices.base import Device, DeviceState
from acq_common.errors import DeviceError, HandleError
from acq_common.priority import raise_priority, starting_at_priority
from formats import open_reader
from .recorder import RecorderError, RunRecorder, RunSummary, preload_writers
from acq_common.layout import run_dir, run_number

log = logging.getLogger("handle.client")

# Between runs the device sends nothing and nothing is written: the threads wait this long
# (woken at once by a prepare or a shutdown) rather than polling; a lab machine may run
# hundreds of clients (benchmarks do), and every wake-up of every thread costs CPU.
IDLE_WAIT_S = 0.5
READ_WAIT_S = 0.2  # a streaming read waits this long for bytes (it returns as soon as some came)
PREPARE_STREAM_WAIT_S = 3.5  # a prepare answers once the device streams, or after this long (the
# coordinator's prepare deadline is 5 s: its reply still comes in time)
RUN_WAIT_S = 0.25  # during a run the writer wakes for a batch, a stop, or at least this often
# The reading thread wakes the writer once this many frames wait (or the fast device's
# ``write_interval_s`` worth, if more); a slow device's frames wait for the writer's
# RUN_WAIT_S. Every wake-up costs, whatever it brings: at 10 Hz a write per frame was half
# a recording client's CPU, and hundreds of clients share one machine in the benchmarks.
WRITE_MIN_FRAMES = 8
# An offset estimate loses this much accuracy a second as it ages (a generous bound of two
# clocks' relative drift), and is kept at most this long against looser new ones.
ESTIMATE_AGING_PPM = 100.0
ESTIMATE_KEEP_NS = 60_000_000_000
# A burst ends early once a probe is among the quickest quarter of the last minute's probes
# (of at least 16): hundreds of clients probing 8 times every few seconds loaded the
# coordinator's time service, and a burst's estimate is its quickest probe. The estimate in
# use is only replaced by one as tight (ESTIMATE_KEEP_NS), so this costs the cut nothing.
PROBE_ENOUGH_QUANTILE = 0.25
PROBE_ENOUGH_MIN = 16


_command_thread = threading.local()  # ``raised``: this command thread asked for the reading priority


@dataclass
class ClientOptions:
    """How a client runs (everything but the device)."""

    client_id: str
    data_dir: str
    zenoh: ZenohSettings = field(default_factory=ZenohSettings)
    ntp_server: str | None = None
    ntp_port: int = 123
    status_period_s: float = 1.0
    # 30 Hz per stream looks live in a viewer; the samples go out DROP, low priority
    live_hz: float = 30.0
    probe_period_s: float = 5.0
    probe_count: int = 8
    stop_grace_s: float = 0.3  # samples stamped before the stop may still be in flight
    # A run closes once its device's samples have reached the stop (device time): a host that
    # held the reader back at the stop leaves them waiting in the port, not lost. A device that
    # streams but never gets there (or a reader starved for longer) closes it this long after
    # the stop; a silent one is lost sooner (its driver's silence timeout).
    stop_wait_s: float = 3.0
    max_backlog: int = 2_000_000  # frames queued for the writer before acquisition starts dropping
    # A fast device's frames are written about this often, one block per stream and file.
    # Longer saves little CPU but holds the interpreter lock longer per write, delaying the
    # reads (20 ms: replay timing p99 1.2-1.6 ms at speed 10; 50 ms: 1.8-2.8 ms). A slow
    # device's are written WRITE_MIN_FRAMES at a time, or every RUN_WAIT_S.
    write_interval_s: float = 0.02
    # During a run, an offset estimate further than this from the previous one is not applied:
    # it is written to the files flagged as a jump and reported (a forged or broken time reference
    # must not move the run's cut instants). NTP-disciplined clocks move by far less.
    max_offset_jump_ns: int = 50_000_000
    read_priority: bool = True  # the reading thread asks for a higher priority (acq_common/priority.py)
    clock: Callable[[], int] = time.time_ns

    def __post_init__(self) -> None:
        P.check_name(self.client_id, "client id")


class AcqClient:
    """A device client. ``serve(stop_event)`` runs it until the event is set."""

    def __init__(self, device: Device, options: ClientOptions) -> None:
        self.dev = device
        self.opt = options
        self.id = options.client_id
        self.keys = P.Keys(options.zenoh.prefix)
        self.clock = options.clock
        self._lock = threading.RLock()  # guards the recorder and run state
        # The scheduled instants alone (no I/O under it): a start takes only this, never waiting behind
        # a writer, status or clock thread that holds the lock above. Those run at an ordinary priority,
        # below the command thread's: in the first run of 256 clients on two cores, 22 starts waited
        # over 10 ms for the lock, up to 0.7 s (8, up to 0.34 s, without it: the machine itself).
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
        self._known_warned = False
        self.received: dict[str, int] = {}
        self._rates: dict[str, float] = {}
        self._latest: dict[str, Frame] = {}
        self._run_base = (0, 0)  # device dropped/parse_errors at prepare
        self._sha_cache: dict[str, tuple[int, int, str]] = {}
        self._closed_cache: dict[str, tuple[int, int, str]] = {}
        self.session = None
        self.connected = threading.Event()
        self._since = time.monotonic()  # when the session opened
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
        try:
            if session is not None:
                self.session = session
                self._declare_and_run(stop)
                return
            self.session = self._connect(stop)
            if self.session is None:
                return
            with self.session:
                self._declare_and_run(stop)
        finally:
            self._shutdown(threads)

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
                                explain_refusal(settings.connect or [P.DEFAULT_CONNECT], exc))
                    warned = time.monotonic()
                stop.wait(0.5)
        return None

    def _declare_and_run(self, stop: threading.Event) -> None:
        import zenoh

        s = self.session
        token = s.liveliness().declare_token(self.keys.client(self.id))
        cmd_q = s.declare_queryable(self.keys.client_cmd(self.id), self._on_command)
        files_q = s.declare_queryable(self.keys.client_files(self.id), self._on_files)
        self._status_pub = s.declare_publisher(
            self.keys.client_status(self.id), congestion_control=zenoh.CongestionControl.BLOCK)
        self._live_pubs: dict[str, Any] = {}
        self._since = time.monotonic()
        self.connected.set()
        workers = [threading.Thread(target=f, name=f"{self.id}-{n}", daemon=True)
                   for n, f in (("clock", self._clock_loop), ("status", self._status_loop))]
        for t in workers:
            t.start()
        log.info("%s: connected, device %s", self.id, self.dev.device)
        try:
            stop.wait()
        finally:
            self._halt()
            self._probe_now.set()
            for t in workers:
                t.join(timeout=5)
            for ent in (cmd_q, files_q, token, self._status_pub, *self._live_pubs.values()):
                try:
                    ent.undeclare()
                except Exception:
                    pass

    def _halt(self) -> None:
        """Stop every thread, waking those that wait long."""
        self._stop.set()
        self._acq_wake.set()
        self._status_now.set()
        self._writer_wake.set()

    def _shutdown(self, threads: list[threading.Thread]) -> None:
        self._halt()
        for t in threads:
            t.join(timeout=5)
        with self._lock:
            if self.recorder is not None:
                # what was still queued, and what the device held for its clock's warm-up
                self.recorder.write_blocks(_group(self._drain() + self.dev.release_held()))
                self._finish_run("aborted", "client shut down during the run")
        self.dev.close()

    # -- acquisition thread --------------------------------------------------
    def _acquire(self) -> None:
        if self.opt.read_priority:
            raise_priority(self.id)
        while not self._stop.is_set():
            try:
                self._acquire_loop()
            except Exception as exc:  # a driver bug must not silently end acquisition
                log.exception("%s: acquisition failed", self.id)
                self._set_error(f"acquisition: {type(exc).__name__}: {exc}")
                self._stop.wait(1.0)

    def _acquire_loop(self) -> None:
        next_open = next_check = 0.0
        while not self._stop.is_set():
            self._take_device_events()
            dev = self.dev
            if dev.state == DeviceState.CLOSED:
                if time.monotonic() < next_open:
                    self._stop.wait(0.05)
                    continue
                try:
                    dev.open()
                    self.error = "" if self.error.startswith("device") else self.error
                    self._dev_ready.set()
                    self._status_now.set()
                except DeviceError as exc:
                    self._set_error(f"device: {exc}")
                    next_open = time.monotonic() + 1.0
                    continue
            want = self._want_streaming.is_set()
            try:
                if want and dev.state == DeviceState.OPEN:
                    dev.start()
                    self._streaming.set()
                elif not want and dev.state in (DeviceState.STREAMING, DeviceState.LOST):
                    self._streaming.clear()
                    dev.stop()
            except DeviceError as exc:
                # A command the device did not take (no reply, write error): the link is closed
                # and reopened, as after an unplug, rather than kept and retried as it is.
                self._set_error(f"device: {exc}")
                self._streaming.clear()
                dev.fail(str(exc))
                continue
            if dev.state == DeviceState.OPEN and time.monotonic() >= next_check:
                next_check = time.monotonic() + dev.idle_check_s
                dev.check()  # an unplug while idle is seen now, not at the next run
            if dev.state not in (DeviceState.STREAMING, DeviceState.LOST):
                if want:
                    self._stop.wait(0.05)
                else:  # idle: until the next link check, or a prepare
                    self._acq_wake.wait(min(IDLE_WAIT_S, max(0.0, next_check - time.monotonic())))
                    self._acq_wake.clear()
                continue
            began = self.clock()
            frames = dev.read(READ_WAIT_S)
            if not frames:
                self._caught_up_ns = began  # the port had nothing more for it: all read until then
            if frames:
                if self._produced - self._consumed > self.opt.max_backlog:
                    self._backlog_dropped += len(frames)
                    continue
                self._produced += len(frames)
                self._newest_ns = max(self._newest_ns, frames[-1].t_ns)
                self._queue.put(frames)
                self._latest.update({f.stream: f for f in frames[-64:]})  # for the live view, at once
                if self._produced - self._consumed >= self._wake_frames:
                    self._writer_wake.set()

    def _take_device_events(self) -> None:
        for ev in self.dev.pop_events():
            kind = ev["kind"]
            when = time.strftime("%H:%M:%S", time.localtime(ev["t_ns"] / 1e9))
            if kind == "device_lost":
                log.warning("%s: device %s lost (last sample at %s): %s", self.id, self.dev.device, when, ev["text"])
            elif kind == "device_reconnected":
                lost = (ev["t_ns"] - ev["lost_at_ns"]) / 1e9
                log.warning("%s: device %s back at %s: %.3f s lost", self.id, self.dev.device, when, lost)
                self.error = "" if self.error.startswith("device") else self.error
            else:
                log.warning("%s: %s", self.id, ev["text"])
            self._events.put(ev)
            self._status_now.set()

    # -- writer thread ---------------------------------------------------------
    def _write_loop(self) -> None:
        while not self._stop.is_set():
            try:
                self._write_batches()
            except Exception as exc:  # e.g. a frame that does not fit its stream: close the run, keep serving
                log.exception("%s: writer failed", self.id)
                with self._lock:
                    self._finish_run("error", f"writer: {type(exc).__name__}: {exc}")

    def _write_batches(self) -> None:
        grace = int(self.opt.stop_grace_s * 1e9)
        last_flush = time.monotonic()
        while not self._stop.is_set():
            # Wait until a batch has gathered (the reading thread says so), a run begins or
            # stops, or RUN_WAIT_S: a write costs about the same whatever the block's length,
            # and a wake-up per frame of a slow device costs as much again.
            self._writer_wake.wait(self._writer_wait(grace))
            self._writer_wake.clear()
            batch = self._drain()
            blocks = _group(batch)
            for b in blocks:
                self.received[b.stream] = self.received.get(b.stream, 0) + len(b)
            with self._lock:  # the events taken under it: a prepare drops those from before it
                events = self._take_events()
                rec = self.recorder
                fits = self.dev.take_clock_records()
                if rec is None:
                    continue
                for ev in events:
                    rec.add_outage(ev)
                for r in fits:
                    rec.add_clock(r)
                rec.write_blocks(blocks)
                if not rec.open:  # a write error closed it
                    self._finish_run(rec.summary.closed, rec.error)
                elif rec.due(grace) and not self._in_flight() and self._read_to_stop(rec):
                    self._finish_run("clean", "")
                elif time.monotonic() - last_flush > 1.0:
                    rec.flush()
                    last_flush = time.monotonic()
                else:
                    rec.tick()

    def _take_events(self) -> list[dict[str, Any]]:
        """The device events queued for the writer."""
        out = []
        while not self._events.empty():
            out.append(self._events.get_nowait())
        return out

    def _writer_wait(self, grace_ns: int) -> float:
        """How long the writer may wait for frames: until the run's stop is due, within bounds."""
        rec = self.recorder
        if rec is None:
            return IDLE_WAIT_S
        if rec.stop_client_ns is None:
            return RUN_WAIT_S
        due_in = (rec.close_after_ns(grace_ns) - self.clock()) / 1e9
        return max(0.05, min(RUN_WAIT_S, due_in))

    def _read_to_stop(self, rec: RunRecorder) -> bool:
        """Whether the device's samples up to the stop have been read: one taken at or after
        the stop came in, or a read begun after the stop found nothing (the port held no
        more: a device that stopped sending, a replay at its end), or the device is not
        streaming (lost: nothing more will come), or ``stop_wait_s`` has passed since the stop.

        The stop is an instant of the samples' time, not of when the host reads them: a reader
        held back by a busy host around the stop finds the last samples waiting, and closing
        at the stop's host time lost them (seconds of a run's end, on a loaded machine)."""
        stop = rec.stop_client_ns
        if self._newest_ns >= stop or self._caught_up_ns >= stop or self.dev.state != DeviceState.STREAMING:
            return True
        return self.clock() >= stop + int(self.opt.stop_wait_s * 1e9)

    def _in_flight(self) -> bool:
        """Frames read but not yet written: held by the device's clock warm-up, or queued.

        A run shorter than the warm-up (about a second after the stream starts) would
        otherwise close before its samples are released, and hold none of them."""
        return self.dev.holding() or self._produced != self._consumed

    def _drain(self) -> list[Frame]:
        """The frames queued (100,000 at most)."""
        out: list[Frame] = []
        try:
            while len(out) < 100_000:
                out.extend(self._queue.get_nowait())
        except queue.Empty:
            pass
        self._consumed += len(out)
        return out

    # -- run lifecycle (under self._lock) ----------------------------------------
    def _prepare(self, session: str, run: int, name: str, meta: dict[str, Any] | None = None) -> dict[str, Any]:
        rec = self.recorder
        if rec is not None:
            s = rec.summary
            if (s.session, s.run) == (session, run):
                return {"already": True, "files": s.files}
            raise P.ProtocolError(f"busy with {s.session} run {s.run}; stop it first")
        if not self._dev_ready.wait(3.0) or not self._device_back(2.0 * self.dev.retry_interval_s):
            raise RecorderError(f"device {self.dev.device} is not connected: {self.dev.stats.last_error or self.error}")
        header = Header(
            device=self.dev.device, streams=list(self.dev.streams), client_id=self.id,
            session_id=session, run_id=run_dir(run), device_info=dict(self.dev.info),
            config=_jsonable({**self.dev.describe(), "run_name": name, **({"experiment": meta} if meta else {})}),
        )
        self.recorder = RunRecorder(self.opt.data_dir, header, run=run, name=name, clock=self.clock,
                                    rates=self.dev.nominal_rates())
        self._stop_clock_written = False
        self._run_base = (self.dev.stats.dropped + self._backlog_dropped, self.dev.stats.parse_errors)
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
            raise P.ProtocolError(f"{session} run {run} is not prepared on {self.id}")
        client_ns = self._to_client(at_ns)
        if which == "start":
            rec.schedule_start(client_ns, at_ns)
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
        t_coord = P.check_int(msg.get("t_ns"), "t_ns", lo=0)
        kind = check_note_kind(msg.get("kind"))
        text = P.check_text(msg.get("text"), "note")
        rec = self.recorder
        if rec is None or (rec.summary.session, rec.summary.run) != (session, run):
            raise P.ProtocolError(f"{session} run {run} is not being recorded on {self.id}")
        est = self.estimate
        detail = {"coordinator_ns": t_coord, "offset_ns": est.offset_ns if est else None,
                  "error_ns": est.error_ns if est else None}
        event = Event(t_ns=self._to_client(t_coord), kind=kind, text=text, detail=detail)
        if not rec.add_event(event):
            raise RecorderError(f"{session} run {run}: the files are closed ({rec.summary.reason or rec.summary.closed})")
        return {"t_ns": event.t_ns}

    def _finish_run(self, closed: str, reason: str) -> None:
        rec = self.recorder
        if rec is None:
            return
        if rec.open and self.estimate is not None and not self._stop_clock_written:
            rec.add_clock(self._offset_record(self.estimate, "stop"))
        dropped = self.dev.stats.dropped + self._backlog_dropped - self._run_base[0]
        errors = self.dev.stats.parse_errors - self._run_base[1]
        summary = rec.close(closed=closed, reason=reason, dropped=dropped, parse_errors=errors)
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

    # -- clock thread ------------------------------------------------------------
    def _request_probe(self, phase: str) -> None:
        self._probe_phase = phase
        self._probe_now.set()

    def _clock_loop(self) -> None:
        if self.opt.read_priority:  # a probe's t1 and t4: a thread the host holds back widens every bound
            raise_priority(f"{self.id} clock", quiet=True)
        next_probe = 0.0
        while not self._stop.is_set():
            self._probe_now.wait(max(0.0, next_probe - time.monotonic()))
            if self._stop.is_set():
                return
            phase = self._probe_phase if self._probe_now.is_set() else "run"
            self._probe_now.clear()
            self._probe_phase = "run"
            if phase == "prepare" and self._estimate_fresh():
                # Taken within the probe period: the prepare's record is that estimate. A burst now,
                # from every client while hundreds of devices start, would be the loosest of all
                # and would load the coordinator's time service when the run start needs it most.
                est = self.estimate
            else:
                next_probe = time.monotonic() + self.opt.probe_period_s
                est = self._probe()
            ntp = self._ntp() if phase in ("prepare", "stop") else None
            with self._lock:
                rec = self.recorder
                jump = self._jump(est) if rec is not None else None
                if est is not None and jump is None and self._tighter(est):
                    self.estimate = est
                    self._reschedule()
                if rec is None:
                    continue
                if est is not None:
                    rec.add_clock(self._offset_record(est, phase, jump))
                    self._stop_clock_written |= phase == "stop" and jump is None
                if ntp is not None:
                    rec.add_clock(ClockRecord(kind="ntp", t_ns=self.clock(), phase=phase, fields=ntp,
                                              offset_ns=_ntp_offset(ntp)))

    def _estimate_fresh(self) -> bool:
        """Whether the estimate in use was taken within the last probe period."""
        est = self.estimate
        return est is not None and 0 <= self.clock() - est.t_ns < self.opt.probe_period_s * 1e9

    def _tighter(self, est: OffsetEstimate) -> bool:
        """Whether ``est`` should replace the estimate in use: unless its error bound is wider
        than the one in use, aged by a generous drift bound, for up to a minute.

        A burst taken while the machine is busy (hundreds of devices starting at a prepare:
        bounds of 50 ms against 1 ms) would otherwise place the run's cut by the worst
        estimate. Every estimate is still written to the files."""
        prev = self.estimate
        if prev is None:
            return True
        age = est.t_ns - prev.t_ns
        if age > ESTIMATE_KEEP_NS or age < 0:
            return True
        return est.error_ns <= prev.error_ns + age * ESTIMATE_AGING_PPM * 1e-6

    def _jump(self, est: OffsetEstimate | None) -> int | None:
        """During a run: how far ``est`` jumps from the offset in use, when that is beyond the bound."""
        prev = self.estimate
        if est is None or prev is None:
            return None
        jump = est.offset_ns - prev.offset_ns
        if abs(jump) <= self.opt.max_offset_jump_ns + est.error_ns + prev.error_ns:
            return None
        self.clock_jumps += 1
        self.clock_warning = (f"clock offset to the coordinator jumped by {jump / 1e6:+.1f} ms during the run "
                              f"(bound {self.opt.max_offset_jump_ns / 1e6:g} ms): not applied, recorded in the files")
        log.error("%s: %s", self.id, self.clock_warning)
        self._status_now.set()
        return jump

    def _probe(self) -> OffsetEstimate | None:
        unreachable = False
        known = []

        def exchange():
            nonlocal unreachable
            if unreachable:  # one timeout in a burst: the coordinator is away, don't wait for each probe
                return None
            try:
                r = P.call(self.session, self.keys.time, "time", timeout=1.0, id=self.id)
                t2, t3 = P.check_int(r.get("t2"), "t2", lo=0), P.check_int(r.get("t3"), "t3", lo=0)
                if not 0 <= t3 - t2 <= 1_000_000_000:
                    raise P.ProtocolError(f"time reply with t3 - t2 = {t3 - t2} ns")
                known.append(r.get("known"))
                return t2, t3
            except P.RefusedError as exc:
                unreachable = True
                self._warn_once(f"the coordinator's time service refused this client ({exc}); is {self.id!r} a "
                                "client in the lab's roles.toml, with this client's credential?")
                return None
            except P.NoReplyError:
                unreachable = True
                return None
            except (P.RemoteError, P.ProtocolError) as exc:
                log.warning("%s: time reply ignored: %s", self.id, exc)
                return None
        try:
            est = probe_burst(exchange, self.clock, count=self.opt.probe_count, enough_ns=self._enough_delay(),
                              on_probe=lambda p: self._recent_delays.append((p.t4, p.delay_ns)))
        except ClockSyncError:
            return None
        if known and known[-1] is False and self.connected.is_set() and time.monotonic() - self._since > 5:
            self._warn_once(f"the coordinator does not see client {self.id!r}: its declarations are refused. Is "
                            f"{self.id!r} the name of this client's credential, with role client in roles.toml?")
        return est

    def _enough_delay(self) -> int | None:
        """The probe delay that ends a burst early (None: too few probes in the last minute)."""
        recent = self._recent_delays
        while recent and self.clock() - recent[0][0] > ESTIMATE_KEEP_NS:
            recent.popleft()
        if len(recent) < PROBE_ENOUGH_MIN:
            return None
        return sorted(d for _, d in recent)[int(len(recent) * PROBE_ENOUGH_QUANTILE)]

    def _warn_once(self, text: str) -> None:
        if not self._known_warned:
            self._known_warned = True
            log.error("%s: %s", self.id, text)

    def _ntp(self) -> dict[str, Any]:
        try:
            return _jsonable(ntp_status(self.opt.ntp_server, port=self.opt.ntp_port, timeout=1.0))
        except Exception as exc:  # status is informative; a failed query is recorded, not fatal
            return {"ok": False, "reason": f"{type(exc).__name__}: {exc}"}

    def _offset_record(self, est: OffsetEstimate, phase: str, jump: int | None = None) -> ClockRecord:
        fields: dict[str, Any] = {"n": est.n}
        if jump is not None:  # flagged: an importer's fit should leave it out
            fields.update(jump_ns=jump, applied=False, flag="offset_jump",
                          bound_ns=self.opt.max_offset_jump_ns)
        return ClockRecord(kind="offset", t_ns=est.t_ns, phase=phase, offset_ns=est.offset_ns,
                           delay_ns=est.delay_ns, error_ns=est.error_ns, fields=fields)

    # -- status thread -------------------------------------------------------------
    def _status_loop(self) -> None:
        period = 1.0 / self.opt.live_hz if self.opt.live_hz > 0 else self.opt.status_period_s
        next_status = 0.0
        last_counts: dict[str, int] = {}
        last_t = time.monotonic()
        while not self._stop.is_set():
            now = time.monotonic()
            if self._status_now.is_set() or now >= next_status:
                self._status_now.clear()
                if now - last_t >= 0.5:
                    counts = dict(self.received)
                    self._rates = {k: (v - last_counts.get(k, 0)) / (now - last_t) for k, v in counts.items()}
                    last_counts, last_t = counts, now
                self._publish_status()
                next_status = now + self.opt.status_period_s
            if self.opt.live_hz > 0:
                if self._dev_ready.is_set():
                    self._declare_live(self.dev.streams)  # once the device is open, not at a run's start
                self._publish_live()
            # live samples only come while the device streams; until then, the next status
            self._status_now.wait(period if self._want_streaming.is_set() else max(0.0, next_status - time.monotonic()))

    def _publish_status(self) -> None:
        try:
            self._status_pub.put(P.encode(self.status()))
        except Exception as exc:  # the session may be closing
            log.debug("status not published: %s", exc)

    def _publish_live(self) -> None:
        latest, self._latest = self._latest, {}
        for name, f in latest.items():
            msg = {"t_ns": f.t_ns, "seq": f.seq, "values": f.values.tolist()}
            try:
                self._live_pub(name).put(json.dumps(msg, separators=(",", ":")))
            except Exception as exc:
                log.debug("live sample not published: %s", exc)

    def _declare_live(self, streams: list[str]) -> None:
        try:
            for name in streams:
                self._live_pub(name)
        except Exception as exc:  # the session may be closing
            log.debug("live publisher not declared: %s", exc)

    def _live_pub(self, name: str):
        """The live view's publisher of stream ``name`` (status thread only).

        Declared when the device is open, well before a run. Declared at a stream's first
        sample, hundreds of clients declared theirs as their first run started: in four sets
        of runs of 256 clients, the first run's start replies came late every time (13-231 of
        them, by up to 0.3-0.9 s), a later run's in one of eight (docs/coordinator.md)."""
        import zenoh

        pub = self._live_pubs.get(name)
        if pub is None:
            pub = self._live_pubs[name] = self.session.declare_publisher(
                self.keys.live(self.id, name), congestion_control=zenoh.CongestionControl.DROP,
                priority=zenoh.Priority.DATA_LOW)
        return pub

    def state(self) -> str:
        rec = self.recorder
        if rec is None:
            return P.ERROR if self.error else P.IDLE
        if rec.stop_client_ns is not None:
            return P.STOPPING
        return P.RECORDING if rec.started() else P.PREPARED

    def status(self) -> dict[str, Any]:
        """Everything the coordinator needs to know about this client, JSON-able."""
        with self._lock:
            rec = self.recorder
            st = self.dev.stats
            est = self.estimate
            return {
                "id": self.id, "device": self.dev.device, "state": self.state(), "t_ns": self.clock(),
                "device_state": self.dev.state.value, "device_info": dict(self.dev.info),
                "device_outage": self.dev.outage, "device_error": st.last_error,
                "streams": list(self.dev.streams), "received": dict(self.received),
                "rates": {k: round(v, 2) for k, v in self._rates.items()},
                "dropped": st.dropped + self._backlog_dropped, "parse_errors": st.parse_errors,
                "backlog": self._produced - self._consumed, "error": self.error,
                "disk_free": _disk_free(self.opt.data_dir),
                "clock": None if est is None else {
                    "offset_ns": est.offset_ns, "delay_ns": est.delay_ns, "error_ns": est.error_ns,
                    "t_ns": est.t_ns, "jumps": self.clock_jumps, "warning": self.clock_warning},
                "run": None if rec is None else {
                    **rec.summary.to_dict(), "state": self.state(),
                    "dropped": st.dropped + self._backlog_dropped - self._run_base[0]},
                "last_run": None if self.last_run is None else self.last_run.to_dict(),
            }

    # -- command queryable -------------------------------------------------------
    def _on_command(self, query) -> None:
        if self.opt.read_priority and not getattr(_command_thread, "raised", False):
            # A run's commands are on the critical path of a scheduled start: the thread that
            # answers them runs at the reading thread's priority too.
            _command_thread.raised = True
            raise_priority(f"{self.id} commands", quiet=True)
        P.serve(query, self._command, P.CLIENT_OPS, log)

    def _command(self, msg: dict[str, Any]) -> bytes:
        op = msg["op"]
        if op == "ping":
            return P.ok(id=self.id, t_ns=self.clock())
        if op == "state":
            return P.ok(status=self.status())
        if op in ("start", "stop"):  # the critical path of a scheduled instant: not behind the client's lock
            session = P.check_name(msg.get("session"), "session")
            run = P.check_int(msg.get("run"), "run", lo=1, hi=999_999)
            with self._schedule_lock:
                out = self._schedule(op, session, run, P.check_int(msg.get("at_ns"), "at_ns", lo=0))
            if op == "stop":  # not at a start: hundreds of statuses at once delayed the other clients' replies
                self._status_now.set()
            return P.ok(id=self.id, state=self.state(), **out)
        with self._lock:
            if op == "abort":
                reason = P.check_text(msg.get("reason", "aborted by the operator"), "reason", 200)
                rec = self.recorder
                if rec is not None and msg.get("run") is not None and (rec.summary.session, rec.summary.run) != (
                        P.check_name(msg.get("session"), "session"), P.check_int(msg.get("run"), "run", lo=1)):
                    return P.ok(aborted=False)  # an abort of another run leaves this one alone
                self._finish_run("aborted", reason)
                return P.ok(aborted=rec is not None)
            session = P.check_name(msg.get("session"), "session")
            run = P.check_int(msg.get("run"), "run", lo=1, hi=999_999)
            if op == "note":
                return P.ok(id=self.id, **self._note(session, run, msg))
            name = msg.get("name") or ""
            if name:
                P.check_name(name, "run name")
            out = self._prepare(session, run, name, check_run_meta(msg.get("meta")))
        self._status_now.set()
        return P.ok(id=self.id, state=self.state(), **out)

    # -- file queryable ----------------------------------------------------------
    def _on_files(self, query) -> None:
        P.serve(query, self._files, P.FILE_OPS, log)

    def _files(self, msg: dict[str, Any]):
        session = P.check_name(msg.get("session"), "session")
        folder = os.path.join(os.path.realpath(self.opt.data_dir), session)
        if msg["op"] == "list":
            return P.ok(files=self._list_files(session, folder))
        rel = P.check_relpath(msg.get("path"))
        if not os.path.basename(rel).startswith(self.id + "."):
            raise P.ProtocolError(f"{rel} is not a file of client {self.id}")
        offset = P.check_int(msg.get("offset", 0), "offset", lo=0)
        size = P.check_int(msg.get("size", P.CHUNK_BYTES), "size", lo=1, hi=P.MAX_CHUNK_BYTES)
        path = os.path.join(folder, rel)
        try:
            with open(path, "rb") as f:
                total = os.fstat(f.fileno()).st_size
                f.seek(offset)
                data = f.read(size)
        except FileNotFoundError:
            raise P.ProtocolError(f"{session}/{rel}: no such file on {self.id}") from None
        except OSError as exc:
            raise RecorderError(f"{session}/{rel}: cannot read: {exc.strerror}") from exc
        return data, P.encode({"offset": offset, "n": len(data), "size": total})

    def _list_files(self, session: str, folder: str) -> list[dict[str, Any]]:
        with self._lock:
            rec = self.recorder
            busy = set(rec.summary.files) if rec is not None and rec.summary.session == session else set()
        out = []
        try:
            runs = sorted(d for d in os.listdir(folder) if run_number(d) is not None)
        except FileNotFoundError:
            return out
        for d in runs:
            for sfx in (".xml", ".mcap"):
                rel = f"{d}/{self.id}{sfx}"
                path = os.path.join(folder, rel)
                if not os.path.isfile(path):
                    continue
                entry = {"path": rel, "size": os.path.getsize(path), "complete": rel not in busy}
                if entry["complete"]:
                    entry["sha256"] = self._sha256(path)
                    entry["closed"] = self._closed_state(path)
                out.append(entry)
        return out

    def _closed_state(self, path: str) -> str:
        """How a finished file closed, from its footer: clean, error, disk_full, aborted, or ``cut``
        (no footer: the client was killed or the machine went down while it was recording)."""
        st = os.stat(path)
        cached = self._closed_cache.get(path)
        if cached and cached[:2] == (st.st_size, st.st_mtime_ns):
            return cached[2]
        try:
            with open_reader(path, strict=False) as reader:
                for _ in reader.blocks():
                    pass
                state = reader.footer.closed if reader.footer is not None else "cut"
        except (OSError, HandleError):
            state = "cut"
        self._closed_cache[path] = (st.st_size, st.st_mtime_ns, state)
        return state

    def _sha256(self, path: str) -> str:
        st = os.stat(path)
        cached = self._sha_cache.get(path)
        if cached and cached[:2] == (st.st_size, st.st_mtime_ns):
            return cached[2]
        h = hashlib.sha256()
        with open(path, "rb") as f:
            for chunk in iter(lambda: f.read(1 << 20), b""):
                h.update(chunk)
        self._sha_cache[path] = (st.st_size, st.st_mtime_ns, h.hexdigest())
        return h.hexdigest()

    def _set_error(self, text: str) -> None:
        if text != self.error:
            log.error("%s: %s", self.id, text)
        self.error = text
        self._status_now.set()


def _open_session(conf, cid: str, at_priority: bool):
    """``zenoh.open``; with ``at_priority``, Zenoh's network threads (started by the first session of
    the process) run at the reading priority: they carry the commands' replies and the clock
    probes, and on a busy machine a reply handled in a millisecond waited there for hundreds."""
    import zenoh

    if not at_priority:
        return zenoh.open(conf)
    with starting_at_priority(f"{cid} network"):
        return zenoh.open(conf)


def _disk_free(folder: str) -> int | None:
    """Bytes free on the disk holding ``folder`` (or its nearest existing parent)."""
    path = os.path.abspath(folder)
    while not os.path.isdir(path) and os.path.dirname(path) != path:
        path = os.path.dirname(path)
    try:
        return shutil.disk_usage(path).free
    except OSError:
        return None


def _group(frames: list[Frame]) -> list[FrameBlock]:
    """Frames (maybe of several streams) as one block per stream, in arrival order."""
    if not frames:
        return []
    by: dict[str, list[Frame]] = {}
    for f in frames:
        by.setdefault(f.stream, []).append(f)
    return [FrameBlock.from_frames(name, fs) for name, fs in by.items()]


def _jsonable(d: Any) -> Any:
    return json.loads(json.dumps(d, default=str))


def _ntp_offset(ntp: dict[str, Any]) -> int | None:
    server = ntp.get("server") or {}
    off = server.get("offset_ns")
    return int(off) if isinstance(off, (int, float)) else None


__all__ = ["AcqClient", "ClientOptions"]
