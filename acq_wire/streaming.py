"""What every serial-device simulator shares: a thread, and a streaming clock that sends records
at the configured rate on an absolute schedule (no drift from per-tick overhead).

A simulator subclass implements ``on_bytes`` (answer commands) and ``next_record`` (one
streamed record); the base runs both in one thread, on a :class:`~acq_wire.link.SerialLink`.
:class:`SimulatorGroup` serves many simulators from one thread.
"""

from __future__ import annotations

import select
import threading
import time
from abc import ABC, abstractmethod
from collections import deque
from collections.abc import Callable
from typing import Any, NamedTuple

from acq_common.priority import precise_timers, raise_hardware_priority, raise_realtime_priority

from .link import SerialLink, SimulatorLink

# At rates from 1 kHz up (replays at --speed > 1), records taken within one USB full-speed
# frame are written together at the frame's end, as a USB serial adapter hands the host what
# arrived during a frame: never before a record was taken. It saves a write and a read
# wake-up per record there. Below, each record is written when it is taken (the links of
# the Bluetooth devices have no such frames, and a USB frame's 1 ms phase, drifting slowly
# against a slower device's period, would only blur the measure of the timestamps).
USB_FRAME_S = 0.001
USB_BATCH_HZ = 1000.0  # below this rate each record is written when it is taken
BUILD_LEAD_S = 0.0005  # a record is built this long (at most half its interval) before it is sent


def usb_frame_end(t: float) -> float:
    """The end of the USB frame (1 ms slots of the monotonic clock) in which instant ``t`` falls."""
    return (int(t / USB_FRAME_S) + 1) * USB_FRAME_S


class RecordPlan(NamedTuple):
    """The next record's due instant, when it is sent, and when it is built (monotonic)."""

    due: float
    send_at: float
    build_at: float


class SimulatorThread(ABC):
    """A simulator running in a background thread: ``start()``, ``stop()``, or ``with sim:``.

    Subclasses implement ``run`` (until ``self._stop`` is set) and ``_release``
    (close the link or bus), and call ``_init_thread()`` from their constructor.
    """

    device: str = ""

    def _init_thread(self) -> None:
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None

    @abstractmethod
    def run(self) -> None:
        """Simulate until stopped."""

    @abstractmethod
    def _release(self) -> None:
        """Close what the simulator talks on (after its thread ended)."""

    def start(self):
        """Run in a background thread until :meth:`stop` (already running: nothing more; two
        threads would each send the next record, one of them a period early)."""
        if self._thread is not None and self._thread.is_alive():
            return self
        self._thread = threading.Thread(target=self.run, name=f"sim-{self.device}", daemon=True)
        self._thread.start()
        return self

    def request_stop(self) -> None:
        """Ask the thread to end, without waiting (stopping many: ask all, then :meth:`stop` each)."""
        self._stop.set()

    def stop(self) -> None:
        self._stop.set()
        if self._thread is not None:
            self._thread.join(timeout=5)
        self._release()

    def __enter__(self):
        return self.start()

    def __exit__(self, *exc) -> None:
        self.stop()


class SerialSimulator(SimulatorThread):
    """Base of the serial simulators (CyberGlove, Liberty, sensing can, Tekscan bridge).

    ``rate_hz`` is the streaming rate. ``schedule`` (optional) gives the send
    time of record ``k`` in seconds after streaming started, or ``None`` when
    there is nothing more to send; the default is ``k / rate_hz``. Replay uses
    it to reproduce recorded timing. ``next_record`` receives that scheduled
    time. ``anchor`` (a ``time.monotonic()`` value), when set, is the instant
    schedule times count from instead of the start of streaming: several
    simulators given one anchor keep their recorded relative timing.
    ``sent_ns`` (when ``keep_send_times``) records the wall-clock time
    each record was written, for jitter benchmarks.

    ``drift_ppm`` makes the device's clock run fast (positive) or slow against
    the host's, as a real device's crystal does: schedule times are device
    time, so record ``k`` is due ``schedule(k) / (1 + drift_ppm * 1e-6)``
    seconds after the start. ``truth`` (when ``keep_truth``) holds each
    record's true instant, ``(seq, t_ns)``: the device counter it carries and
    the wall-clock time it was due (taken), before any delay of writing it.
    """

    # How long a quiet loop waits before it looks at its stop flag again (a command or a
    # due record wakes it sooner); many simulators in one process may wait longer.
    poll_s: float = 0.05

    def __init__(
        self,
        link: SimulatorLink,
        *,
        rate_hz: float,
        keep_send_times: bool = False,
        schedule: Callable[[int], float | None] | None = None,
        drift_ppm: float = 0.0,
        keep_truth: bool = False,
    ) -> None:
        self.link = link
        self.drift_ppm = float(drift_ppm)
        self.truth: list[tuple[int, int]] | None = [] if keep_truth else None
        self.rate_hz = float(rate_hz)
        self.schedule = schedule or self._fixed_rate
        self.streaming = False
        self.records_missed = 0  # slots that fell due while a resumed schedule was stopped
        self._records_built = 0  # records of streaming batches handed to the link
        self._records_taken = 0  # ... of which the link has taken every byte
        self._marks: deque[tuple[int, int]] = deque()  # (link bytes up to a batch's end, records up to it)
        self.keep_send_times = keep_send_times
        self.sent_ns: list[int] = []
        self._init_thread()
        self._anchor: float | None = None
        self._stream_t0 = 0.0
        self._k = 0  # records sent since streaming started
        self._t0 = time.monotonic()

    default_rate_hz: float = 100.0
    baudrate: int = 115200

    @classmethod
    def open(cls, *, rate_hz: float | None = None, url: str | None = None,
             keep_send_times: bool = False, drift_ppm: float = 0.0, keep_truth: bool = False,
             **options: Any) -> "SerialSimulator":
        """A simulator on a new pseudo-terminal (or on ``url``), not yet running; ``options``
        (its signal ``source``, ...) go to the subclass's constructor."""
        link = SerialLink.open(url, baudrate=cls.baudrate)
        try:
            sim = cls(link, rate_hz=rate_hz or cls.default_rate_hz, keep_send_times=keep_send_times, **options)
            sim.drift_ppm = float(drift_ppm)
            sim.truth = [] if keep_truth else None
            return sim
        except BaseException:
            link.close()
            raise

    @property
    def driver_config(self) -> dict:
        """How the device's driver connects to this simulator."""
        return {"port": self.link.where}

    # -- for subclasses -----------------------------------------------------
    @abstractmethod
    def on_bytes(self, data: bytes) -> None:
        """Handle bytes the driver sent (commands); reply with ``self.send``."""

    @abstractmethod
    def next_record(self, t_s: float) -> bytes:
        """The next streamed record, for its scheduled time ``t_s`` (seconds since streaming started)."""

    def send(self, data: bytes) -> None:
        self.link.write(data)

    @property
    def records_sent(self) -> int:
        """Streamed records the link has taken (a pty whose reader is behind holds the rest back)."""
        if not isinstance(self.link, SerialLink):  # a link that does not count what it handed over
            return self._records_built
        self._count_taken(self.link)
        return self._records_taken

    def _count_taken(self, link: SerialLink) -> None:
        """Move the marks the link has taken every byte of into ``_records_taken``."""
        taken = link.written + link.dropped
        while self._marks and self._marks[0][0] <= taken:
            self._records_taken = self._marks.popleft()[1]

    @property
    def anchor(self) -> float | None:
        return self._anchor

    @anchor.setter
    def anchor(self, value: float | None) -> None:
        """A new anchor also moves a schedule that has started but sent nothing yet (a run
        whose start came later than first thought)."""
        self._anchor = value
        if value is not None and self.streaming and self._k == 0:
            self._stream_t0 = max(value, time.monotonic())

    def record_seq(self, k: int) -> int:
        """The device counter of the record just built for slot ``k`` (default: ``k``)."""
        return k

    def start_streaming(self) -> None:
        anchor = self.anchor
        if anchor is not None and self._k > 0:
            self._resume(anchor)
        else:
            # A schedule never counts from an instant already past: a restart replays from now, no burst.
            self._stream_t0 = max(anchor, time.monotonic()) if anchor is not None else time.monotonic()
            self._k = 0
        self.streaming = True

    @property
    def slots_done(self) -> int:
        """Slots of the schedule behind it: records sent, and those that fell due while stopped."""
        return self.records_sent + self.records_missed

    def _resume(self, anchor: float) -> None:
        """An anchored (recorded) schedule restarted part way goes on at the slot due now.

        A driver that lost the device for a while and starts it again must not get the recording
        from its beginning a second time: what fell due while the stream was stopped is missed,
        as from a device that was off (``records_missed``), and nothing is sent twice.
        """
        self._stream_t0 = anchor
        now_s = (time.monotonic() - self._stream_t0) * (1.0 + self.drift_ppm * 1e-6)
        k, step = self._k, 1
        while (t := self.schedule(k + step - 1)) is not None and t < now_s:  # gallop past the due slots
            k, step = k + step, step * 2
        while step > 1:  # then narrow down: slot k is the first not yet due, or the end
            step //= 2
            t = self.schedule(k + step - 1)
            if t is not None and t < now_s:
                k += step
        self.records_missed += k - self._k
        self._k = k

    def _fixed_rate(self, k: int) -> float:
        return k / self.rate_hz

    def stop_streaming(self) -> None:
        self.streaming = False

    def elapsed(self) -> float:
        return time.monotonic() - self._t0

    def _build(self, due: float) -> bytes:
        """The record of the current slot (due at monotonic ``due``), its truth noted."""
        t_s = self.schedule(self._k)
        assert t_s is not None, "a record is built only for a slot of the schedule"
        record = self.next_record(t_s)
        if self.truth is not None:
            wall = time.time_ns() - time.monotonic_ns() + int(due * 1e9)
            self.truth.append((self.record_seq(self._k), wall))
        self._k += 1
        return record

    # -- running ------------------------------------------------------------
    def _release(self) -> None:
        self.link.close()

    def run(self) -> None:
        """Serve commands and stream records until stopped."""
        raise_hardware_priority(type(self).__name__)  # it plays hardware: keep its timing
        precise_timers()
        while not self._stop.is_set():
            plan = self._plan()
            wait = self.poll_s if plan is None else plan.build_at - time.monotonic()
            if self.link.wait_readable(max(0.0, min(wait, self.poll_s))):
                data = self.link.read()
                if data:
                    self.on_bytes(data)
                continue
            if plan is not None and time.monotonic() >= plan.build_at:
                self._emit(plan.due, plan.send_at)

    def _plan(self) -> RecordPlan | None:
        """When the next record is due, sent and built (None when not streaming or the schedule
        has ended)."""
        due = self._due() if self.streaming else None
        if due is None:
            return None
        send_at = usb_frame_end(due) if self.rate_hz >= USB_BATCH_HZ else due
        return RecordPlan(due, send_at, send_at - self._build_lead())

    def _build_lead(self) -> float:
        """How long before its send time a record is built: a device's firmware has its record
        ready when its timer fires, so the time Python takes to build one is not a delay of it."""
        interval = USB_FRAME_S if self.rate_hz >= USB_BATCH_HZ else 1.0 / self.rate_hz
        return min(BUILD_LEAD_S, interval / 2)

    def _due(self) -> float | None:
        """Monotonic time at which the next record is due (None: schedule finished)."""
        t_s = self.schedule(self._k)
        if t_s is None:
            self.streaming = False
            return None
        # The device's clock runs at its own pace, whatever the host does: a simulator that was
        # held up (a busy host, a paused process) sends what fell due meanwhile at once, each
        # record as it was taken, as a device's port hands over its backlog.
        return self._stream_t0 + t_s / (1.0 + self.drift_ppm * 1e-6)

    def _emit(self, due: float, frame_end: float) -> None:
        """Send the record due at ``due`` (monotonic) and every other one taken by the end of its
        USB frame (``frame_end``) or since (a late simulator catches up in one write), at
        ``frame_end`` (the records are built just before)."""
        records = [self._build(due)]
        horizon = max(frame_end, time.monotonic())
        while self.streaming and (next_due := self._due()) is not None and next_due <= horizon:
            records.append(self._build(next_due))
        delay = frame_end - time.monotonic()
        if delay > 0:
            time.sleep(delay)
        if self.keep_send_times:
            self.sent_ns += [time.time_ns()] * len(records)
        try:
            self.send(records[0] if len(records) == 1 else b"".join(records))
        except OSError:
            return
        self.note_sent(len(records))

    def note_sent(self, n: int) -> None:
        """Count ``n`` records just given to :meth:`send` (streamed, or answers to polls)."""
        self._records_built += n
        if isinstance(self.link, SerialLink):
            self._marks.append((self.link.written + self.link.dropped + self.link.pending, self._records_built))
            self._count_taken(self.link)  # read or not, the marks stay few: a simulator runs for hours


class SimulatorGroup:
    """Several serial simulators on pseudo-terminals served by one thread, for benchmarks that
    host hundreds of simulated devices on one machine.

    A thread per simulator wakes for every record of every device; here one thread waits on
    all their ptys at once. Each stream starts on the group's grid (the next multiple of its
    period on the monotonic clock, at most one period after the start command, as a device
    sampling on its own timer would), so the group's simulators at one rate send at the same
    instants and one wake-up serves them all. The simulators are not started on their own:
    :meth:`start` runs the group, :meth:`stop` ends it and releases every simulator.
    """

    def __init__(self, sims: list[SerialSimulator], poll_s: float = 0.5, *, realtime: bool = False) -> None:
        self._by_fd: dict[int, SerialSimulator] = {}
        self._links: dict[int, SerialLink] = {}  # the same simulators' links, by their pty's fd
        for s in sims:
            if not isinstance(s.link, SerialLink) or s.link.pty is None:
                raise ValueError("a simulator group serves pseudo-terminals only")
            self._by_fd[s.link.pty.master_fd] = s
            self._links[s.link.pty.master_fd] = s.link
        self.sims = list(sims)
        self.poll_s = poll_s
        self.realtime = realtime  # its thread in the real-time class where allowed (a process of simulators only)
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None

    def start(self) -> "SimulatorGroup":
        self._thread = threading.Thread(target=self.run, name="sim-group", daemon=True)
        self._thread.start()
        return self

    def stop(self) -> None:
        self._stop.set()
        if self._thread is not None:
            self._thread.join(timeout=5)
        for s in self.sims:
            s._release()

    def run(self) -> None:
        # it plays hardware, as a simulator's own thread does
        if not (self.realtime and raise_realtime_priority("SimulatorGroup")):
            raise_hardware_priority("SimulatorGroup")
        precise_timers()
        while not self._stop.is_set():
            plans = [(fd, s, s._plan()) for fd, s in self._by_fd.items()]
            now = time.monotonic()
            wait = min([self.poll_s] + [p.build_at - now for _, _, p in plans if p is not None])
            backlog = [fd for fd, link in self._links.items() if link.pending]
            readable, writable, _ = select.select(list(self._by_fd), backlog, [], max(0.0, wait))
            for fd in writable:
                self._links[fd].hand_over()
            for fd in readable:
                self._command(self._by_fd[fd])
            # Those that took a command have stale plans (it may have started or stopped their
            # stream); the others' records go out as due, so that commands to some never hold
            # back the rest.
            commanded = set(readable)
            now = time.monotonic()
            for fd, s, p in plans:
                if p is not None and now >= p.build_at and fd not in commanded:
                    s._emit(p.due, p.send_at)

    def _command(self, sim: SerialSimulator) -> None:
        data = sim.link.read()
        if not data:
            return
        was = sim.streaming
        sim.on_bytes(data)
        if sim.streaming and not was and sim.anchor is None and sim._k == 0:
            period = 1.0 / sim.rate_hz
            sim._stream_t0 = -(-sim._stream_t0 // period) * period  # onto the grid
