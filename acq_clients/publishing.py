"""The client's status thread: its status (about 1 Hz and on every change) and live samples.

The status is everything the coordinator needs to know about the client; the live
samples (decimated, the latest per stream) feed the operator's viewers. A mixin of
:class:`acq_clients.client.AcqClient`, whose ``__init__`` sets the state used here.
"""

from __future__ import annotations

import json
import logging
import os
import shutil
import time
from collections import deque
from typing import Any

from acq_common import messages
from acq_common.errors import FormatError
from formats.camera.frames import EncodedFrame
from formats.camera.thumbnail import LIVE_PERIOD_NS, pack_live, thumbnail
from formats.frames import Frame

from .client_state import ClientState

log = logging.getLogger("handle.client")
# A coordinator that was just reached (started, restarted, a link mended) may not serve its
# time service yet: a refusal within this long of reaching it blames nobody.
REFUSAL_GRACE_S = 3.0
# A status thread held off the processor for a while sends the slots it missed, up to this
# many a stream (8 live periods); the acquisition thread looks at most at this many samples
# of a read for the start of a slot.
LIVE_BACKLOG = 8
NOTED_OF_A_READ = 64


class StatusPublishing(ClientState):
    """The status thread and status of :class:`~acq_clients.client.AcqClient`."""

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
                self._watch_coordinator()
                next_status = now + self.opt.status_period_s
            if self.opt.live_hz > 0:
                if self._dev_ready.is_set():
                    self._declare_live(self.dev.streams)  # once the device is open, not at a run's start
                self._live_wake.clear()
                self._publish_live()
            if self.opt.live_hz > 0 and self._want_streaming.is_set():
                # woken as a sample begins a live slot (the acquisition thread), so a sample goes out
                # as it arrives and every slot of device time sends one; a status wanted meanwhile
                # waits at most a period
                self._live_wake.wait(period)
            else:  # live samples only come while the device streams; until then, the next status
                self._status_now.wait(max(0.0, next_status - time.monotonic()))

    def _coordinator_up(self) -> bool | None:
        """Whether the session reaches a router (the coordinator's); None: cannot tell (closing)."""
        session = self.zsession
        if session is None:
            return None
        try:
            up = bool(session.info.routers_zid())
        except Exception:
            return None
        if not up:
            self._coord_up_since = None
        elif self._coord_up_since is None:
            self._coord_up_since = time.monotonic()
        return up

    def _coordinator_settled(self) -> bool:
        """The coordinator has been reachable for REFUSAL_GRACE_S: a refusal now is one."""
        up = self._coordinator_up()
        since = self._coord_up_since  # set when up (None again once the status thread sees it lost)
        return bool(up) and since is not None and time.monotonic() - since >= REFUSAL_GRACE_S

    def _watch_coordinator(self) -> None:
        """Say when the coordinator is lost and when it is back (the recording goes on either way)."""
        up = self._coordinator_up()
        if up is None or up == self._coord_up:
            return
        now = time.monotonic()
        if not up:
            self._coord_lost_at = now
            log.warning("%s: lost the coordinator at %s (no link to it: it stopped, or the network is cut); "
                        "recording goes on to this disk, and the coordinator learns where this client stands "
                        "when it is back", self.id, time.strftime("%H:%M:%S"))
        elif self._coord_lost_at is not None:
            log.warning("%s: the coordinator is back after %.1f s", self.id, now - self._coord_lost_at)
            self._since = now  # a registry that has not seen this client yet is no refusal for a while
            self._coord_lost_at = None
        self._coord_up = up

    def _publish_status(self) -> None:
        self._status_seq += 1  # the coordinator counts the statuses it never took by the gaps
        try:
            self._status_pub.put(messages.encode({**self.status(), "seq": self._status_seq}))
        except Exception as exc:  # the session may be closing
            log.debug("status not published: %s", exc)

    def _live_slot(self, f: Frame | EncodedFrame) -> int:
        """The live slot of a sample's instant (device time): a frame stream's thumbnails have
        slots of their own (formats/camera/thumbnail.py), every other stream one per 1/live_hz."""
        return f.t_ns // (LIVE_PERIOD_NS if isinstance(f, EncodedFrame) else self._live_period_ns)

    def _note_live(self, frames: list[Any]) -> None:
        """Note the first sample of each stream in each live slot (acquisition thread: the last
        :data:`NOTED_OF_A_READ` samples of a read), and wake the status thread to send them."""
        if not self._live_period_ns:
            return
        noted = False
        for f in frames[-NOTED_OF_A_READ:]:
            slot = self._live_slot(f)
            last = self._live_noted.get(f.stream)
            if last is None or slot > last or slot < last - 1:  # a clock set back starts afresh
                self._live_noted[f.stream] = slot
                pending = self._live_pending.get(f.stream)
                if pending is None:
                    pending = self._live_pending[f.stream] = deque(maxlen=LIVE_BACKLOG)
                pending.append(f)
                noted = True
        if noted:
            self._live_wake.set()

    def _publish_live(self) -> None:
        """Send each stream's noted samples, one a slot; of a frame stream only the newest (a
        thumbnail takes milliseconds to make, and the viewers show the newest)."""
        for name, pending in list(self._live_pending.items()):
            frames = []
            while pending:
                frames.append(pending.popleft())
            if frames and isinstance(frames[-1], EncodedFrame):
                frames = frames[-1:]
            for f in frames:
                payload = self._live_payload(f)
                if payload is None:
                    continue
                try:
                    self._live_pub(name).put(payload)
                except Exception as exc:
                    log.debug("live sample not published: %s", exc)

    def _live_payload(self, f: Frame | EncodedFrame) -> bytes | str | None:
        if isinstance(f, EncodedFrame):
            return self._live_picture(f)
        return json.dumps({"t_ns": f.t_ns, "seq": f.seq, "values": f.values.tolist()}, separators=(",", ":"))

    def _live_picture(self, f: EncodedFrame) -> bytes | None:
        """A frame's live thumbnail message; None for a frame that has none (H.264) or is damaged."""
        try:
            th = thumbnail(f)
        except FormatError as exc:  # the recording keeps the frame as it came; the live view shows the next
            log.debug("%s: no live picture: %s", self.id, exc)
            return None
        return None if th is None else pack_live(th)

    def _declare_live(self, streams: list[str]) -> None:
        try:
            for name in streams:
                self._live_pub(name)
        except Exception as exc:  # the session may be closing
            log.debug("live publisher not declared: %s", exc)

    def _live_pub(self, name: str):
        """The live view's publisher of stream ``name`` (status thread only).

        Declared when the device is open, well before a run, never at a run's start: hundreds
        of clients declaring theirs at once delay the start's replies
        (docs/results/bench_coordinator.md)."""
        import zenoh

        pub = self._live_pubs.get(name)
        if pub is None:
            session = self.zsession
            assert session is not None, "the status thread runs only while the client has its session"
            pub = self._live_pubs[name] = session.declare_publisher(
                self.keys.live(self.id, name), congestion_control=zenoh.CongestionControl.DROP,
                priority=zenoh.Priority.DATA_LOW)
        return pub

    def state(self) -> str:
        rec = self.recorder
        if rec is None:
            return messages.ERROR if self.error else messages.IDLE
        if rec.stop_client_ns is not None:
            return messages.STOPPING
        return messages.RECORDING if rec.started() else messages.PREPARED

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
                "rejected": dict(st.rejected),
                "backlog": self._produced - self._consumed, "error": self.error,
                "disk_free": _disk_free(self.opt.data_dir), "clock_slew": self.clock_slew,
                "clock": None if est is None else {
                    "offset_ns": est.offset_ns, "delay_ns": est.delay_ns, "error_ns": est.error_ns,
                    "t_ns": est.t_ns, "jumps": self.clock_jumps, "warning": self.clock_warning},
                "run": None if rec is None else {
                    **rec.summary.to_dict(), "state": self.state(),
                    "dropped": st.dropped + self._backlog_dropped - self._run_base[0],
                    **dict(zip(("parse_errors", "rejected"), self._run_faults()))},
                "last_run": None if self.last_run is None else self.last_run.to_dict(),
            }



def _disk_free(folder: str) -> int | None:
    """Bytes free on the disk holding ``folder`` (or its nearest existing parent)."""
    path = os.path.abspath(folder)
    while not os.path.isdir(path) and os.path.dirname(path) != path:
        path = os.path.dirname(path)
    try:
        return shutil.disk_usage(path).free
    except OSError:
        return None
