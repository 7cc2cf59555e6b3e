"""The client's writer thread: it drains the frame queue into the run's files.

It cuts the scheduled window, writes both files, and closes them once the stop has
passed and the device's samples up to it have been read. A mixin of
:class:`acq_clients.client.AcqClient`, whose ``__init__`` sets the state used here.
"""

from __future__ import annotations

import logging
import queue
import time
from typing import Any

from formats.camera.frames import block_of
from formats.frames import Frame, FrameBlock
from formats.meta import STOP_LATE, Event

from .acquisition import IDLE_WAIT_S
from .client_state import ClientState
from .devices.base import DeviceState
from .recorder import RunRecorder

log = logging.getLogger("handle.client")

RUN_WAIT_S = 0.25  # during a run the writer wakes for a batch, a stop, or at least this often
# The reading thread wakes the writer once this many frames wait (or the fast device's
# ``write_interval_s`` worth, if more); a slow device's frames wait for the writer's
# RUN_WAIT_S. Every wake-up costs, whatever it brings, so a slow device's frames are written
# in batches, not one by one (docs/results/bench_coordinator.md).
WRITE_MIN_FRAMES = 8


class WriterThread(ClientState):
    """The writer thread of :class:`~acq_clients.client.AcqClient`."""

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
                if rec.summary.stop_late_ns and not rec.stop_late_noted:
                    rec.stop_late_noted = rec.add_event(_stop_late(rec))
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
        assert stop is not None, "asked only once the run's stop is due, so scheduled"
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



def _group(frames: list[Frame]) -> list[FrameBlock]:
    """Frames (maybe of several streams) as one block per stream, in arrival order."""
    if not frames:
        return []
    by: dict[str, list[Frame]] = {}
    for f in frames:
        by.setdefault(f.stream, []).append(f)
    return [block_of(name, fs) for name, fs in by.items()]  # a FrameBlock, or a camera's EncodedBlock


def _stop_late(rec: RunRecorder) -> Event:
    """The event that names the samples a late stop left in the files (those from its instant on)."""
    late, stop = rec.summary.stop_late_ns, rec.stop_client_ns
    assert stop is not None, "a stop is late only once it is scheduled"
    return Event(t_ns=stop, end_ns=stop + late, kind=STOP_LATE,
                 text=f"the stop reached this client {late / 1e9:.3f} s after its instant: the samples stamped "
                      "from the instant on were written before it came and are not the run's",
                 detail={"stop_ns": rec.summary.stop_ns, "late_ns": late})
