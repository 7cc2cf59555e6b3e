"""The client's acquisition thread: it owns the device, reads its frames and queues them.

The queue never blocks (a stalled disk must not stall the device); the device's outage
events go to the writer through the client's event queue. A mixin of
:class:`acq_clients.client.AcqClient`, whose ``__init__`` sets the state used here.
"""

from __future__ import annotations

import logging
import time

from acq_common.errors import DeviceError
from acq_common.priority import raise_priority
from formats.meta import SOURCE_MARKER

from .client_state import ClientState
from .devices.base import DeviceState

log = logging.getLogger("handle.client")

# Between runs the device sends nothing and nothing is written: the threads wait this long
# (woken at once by a prepare or a shutdown) rather than polling; a lab machine may run
# hundreds of clients (benchmarks do), and every wake-up of every thread costs CPU.
IDLE_WAIT_S = 0.5
READ_WAIT_S = 0.2  # a streaming read waits this long for bytes (it returns as soon as some came)


class AcquisitionThread(ClientState):
    """The acquisition thread of :class:`~acq_clients.client.AcqClient`."""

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
                self._note_live(frames)  # for the live view, at once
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
            elif kind == SOURCE_MARKER:  # a source's marker (LSL): data for the files, not a warning
                log.debug("%s: marker %s", self.id, ev["text"])
            else:
                log.warning("%s: %s", self.id, ev["text"])
            self._events.put(ev)
            self._status_now.set()

