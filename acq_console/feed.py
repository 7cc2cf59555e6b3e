"""What the operator's live programs see of the lab, over one Zenoh session.

The clients publish decimated live samples (``<prefix>/clients/<id>/live/<stream>``,
DROP, low priority) and their status; the coordinator answers operator commands on
``<prefix>/coord/cmd``. :class:`LabFeed` gathers all of it for the Foxglove bridge
and the browser console:

- live samples go into a mailbox that keeps the newest :data:`MAILBOX` samples of
  each stream (Zenoh's callback threads only append, the oldest falling out, so a
  slow viewer never holds up the session, let alone a recording); a pump thread
  hands them on as they come, at most one per stream in each ``1 / rate_hz`` of the
  samples' own time (device time: the clients send one per slot of their live
  rate, so a stream at that rate passes whole however its samples bunch on the
  way), and counts what it thinned;
- client statuses and presence (liveliness) are handed on as they arrive;
- the coordinator's ``status`` is asked every ``coord_period_s`` on the same
  read-only queryable (``coord/status``) as ``handle status``; :meth:`command`
  sends ``run_start``, ``run_stop`` and ``note`` the way ``handle run`` does.
"""

from __future__ import annotations

import json
import logging
import threading
import time
from collections import deque
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from acq_common import messages
from acq_common.errors import FormatError, HandleError
from formats.camera.thumbnail import Thumbnail, unpack_live
from formats.catalog import ENCODED_STREAMS, StreamSpec, stream
from formats.source_streams import declare_from_info

log = logging.getLogger("handle.live")

DEFAULT_RATE_HZ = 30.0
# samples of one stream kept until the pump takes them: Zenoh hands on a batch's samples
# back to back, and a client held off the processor sends its slots' samples together
MAILBOX = 8
_NO_VALUES = np.zeros(0)


@dataclass(slots=True)
class LiveSample:
    """One decimated live sample of one client's stream."""

    cid: str
    stream: str
    t_ns: int
    seq: int
    values: np.ndarray  # the catalog shape and dtype (float for poses, NaN rows kept); empty for a picture
    arrived_ns: int  # when it reached this process (time.time_ns)
    picture: Thumbnail | None = None  # a frame stream's (camera's) live thumbnail

    @property
    def spec(self) -> StreamSpec:
        return stream(self.stream)


@dataclass
class FeedStats:
    """Counters of the feed: what came, what went on, what was overwritten or refused."""

    received: int = 0
    delivered: int = 0
    thinned: int = 0  # fell out of the mailbox, or a second sample of a slot of device time
    refused: int = 0  # unknown stream or malformed sample
    per_stream: dict[str, int] = field(default_factory=dict)


@dataclass
class _Mailbox:
    """One stream's samples not handed on yet, and the last slot of device time it handed on."""

    payloads: deque[tuple[bytes, int]] = field(default_factory=lambda: deque(maxlen=MAILBOX))
    slot: int | None = None


class LabFeed:
    """Live samples, statuses and the coordinator's state of one lab; ``start()``, then ``close()``.

    ``z`` is an open client-mode Zenoh session (the caller owns and closes it).
    Callbacks run in the feed's own threads: ``on_samples(list[LiveSample])``,
    ``on_status(cid, status)``, ``on_presence(cid, alive)``,
    ``on_coord(status | None, error_text)``.
    """

    def __init__(self, z, keys: messages.Keys, *, rate_hz: float = DEFAULT_RATE_HZ, coord_period_s: float = 1.0,
                 timeout: float = 30.0,
                 on_samples: Callable[[list[LiveSample]], None] | None = None,
                 on_status: Callable[[str, dict[str, Any]], None] | None = None,
                 on_presence: Callable[[str, bool], None] | None = None,
                 on_coord: Callable[[dict[str, Any] | None, str], None] | None = None) -> None:
        if not rate_hz > 0:
            raise messages.ProtocolError(f"live rate must be above 0 Hz, not {rate_hz!r}")
        self.z = z
        self.keys = keys
        self.rate_hz = float(rate_hz)
        self.coord_period_s = coord_period_s
        self.timeout = timeout
        self.on_samples = on_samples or (lambda samples: None)
        self.on_status = on_status or (lambda cid, st: None)
        self.on_presence = on_presence or (lambda cid, alive: None)
        self.on_coord = on_coord or (lambda st, err: None)
        self.stats = FeedStats()
        self._boxes: dict[str, _Mailbox] = {}
        self._ready: set[str] = set()  # the keys whose mailbox holds samples
        self._period_ns = round(1e9 / self.rate_hz)
        self._lock = threading.Lock()
        self._wake = threading.Event()
        self._stop = threading.Event()
        self._coord_now = threading.Event()
        self._entities: list[Any] = []
        self._threads: list[threading.Thread] = []

    # -- life ------------------------------------------------------------------------------
    def start(self) -> "LabFeed":
        z = self.z
        self._entities = [
            z.declare_subscriber(self.keys.live_any(), self._on_live),
            z.declare_subscriber(self.keys.status_any, self._on_status_sample),
            z.liveliness().declare_subscriber(self.keys.clients_any, self._on_token, history=True),
        ]
        self._threads = [threading.Thread(target=f, name=f"feed-{n}", daemon=True)
                         for n, f in (("pump", self._pump), ("coord", self._coord_loop))]
        for t in self._threads:
            t.start()
        return self

    def close(self) -> None:
        self._stop.set()
        self._wake.set()
        self._coord_now.set()
        for ent in self._entities:
            try:
                ent.undeclare()
            except Exception:  # the session may be closing already
                pass
        for t in self._threads:
            t.join(timeout=10)

    def __enter__(self) -> "LabFeed":
        return self.start()

    def __exit__(self, *exc) -> None:
        self.close()

    # -- operator commands (the path and ops of `handle run` / `handle status`) -----------
    def command(self, op: str, **fields: Any) -> dict[str, Any]:
        """Call the coordinator's command queryable; raises RemoteError / NoReplyError."""
        if op not in messages.COORD_OPS:
            raise messages.ProtocolError(f"unknown operator command {op!r} (expected one of {', '.join(messages.COORD_OPS)})")
        try:
            return messages.call(self.z, self.keys.coord_cmd, op, timeout=self.timeout, **fields)
        finally:
            self._coord_now.set()  # show the effect at once

    # -- Zenoh callbacks: constant work, never blocking -------------------------------
    def _on_live(self, sample) -> None:
        key = str(sample.key_expr)
        payload = sample.payload.to_bytes()
        now = time.time_ns()
        with self._lock:
            box = self._boxes.get(key)
            if box is None:
                box = self._boxes[key] = _Mailbox()
            if len(box.payloads) == MAILBOX:
                self.stats.thinned += 1  # the oldest falls out
            box.payloads.append((payload, now))
            self._ready.add(key)
            self.stats.received += 1
        self._wake.set()

    def _on_status_sample(self, sample) -> None:
        try:
            cid = self.keys.client_id_of(str(sample.key_expr))
            st = messages.decode(sample.payload.to_bytes())
        except messages.ProtocolError as exc:
            log.debug("status ignored: %s", exc)
            return
        if isinstance(st, dict) and isinstance(st.get("device_info"), dict):
            self._safe(declare_from_info, st["device_info"])  # a source device's layouts (LSL), for its samples
        self._safe(self.on_status, cid, st)

    def _on_token(self, sample) -> None:
        import zenoh

        try:
            cid = self.keys.client_id_of(str(sample.key_expr))
        except messages.ProtocolError:
            return
        self._safe(self.on_presence, cid, sample.kind == zenoh.SampleKind.PUT)

    # -- pump: hand on each stream's samples as they come, one per slot of device time ----------
    def _pump(self) -> None:
        while not self._stop.is_set():
            self._wake.wait(1.0)
            self._wake.clear()  # before taking: a sample arriving meanwhile wakes the next round
            samples = []
            for key, payload, arrived_ns in self._take():
                s = self._decode(key, payload, arrived_ns)
                if s is not None and self._new_slot(key, s.t_ns):
                    samples.append(s)
            if samples:
                self.stats.delivered += len(samples)
                self._safe(self.on_samples, samples)

    def _take(self) -> list[tuple[str, bytes, int]]:
        with self._lock:
            ready, self._ready = self._ready, set()
            due = [(key, p, t) for key in ready for p, t in self._boxes[key].payloads]
            for key in ready:
                self._boxes[key].payloads.clear()
        return due

    def _new_slot(self, key: str, t_ns: int) -> bool:
        """Whether a sample at ``t_ns`` is its stream's first in its slot of device time (pump
        thread; a clock set back starts afresh); else it is counted thinned."""
        box = self._boxes[key]
        slot = t_ns // self._period_ns
        if box.slot is not None and box.slot - 1 <= slot <= box.slot:
            self.stats.thinned += 1
            return False
        box.slot = slot
        return True

    def _decode(self, key: str, payload: bytes, arrived_ns: int) -> LiveSample | None:
        try:
            cid = self.keys.client_id_of(key)
            name = key.split("/live/", 1)[1]
            if name in ENCODED_STREAMS:
                th = unpack_live(payload)
                sample = LiveSample(cid, name, th.t_ns, th.seq, _NO_VALUES, arrived_ns, th)
            else:
                spec = stream(name)
                msg = json.loads(payload)
                dtype = np.float64 if spec.dtype.kind == "f" else spec.dtype
                values = np.asarray(msg["values"], dtype=dtype).reshape(spec.shape)
                sample = LiveSample(cid, name, int(msg["t_ns"]), int(msg["seq"]), values, arrived_ns)
        except (messages.ProtocolError, FormatError, IndexError, KeyError, TypeError, ValueError) as exc:
            self.stats.refused += 1
            if self.stats.refused in (1, 100, 10_000):
                log.warning("live sample on %s refused (%d so far): %s", key, self.stats.refused, exc)
            return None
        self.stats.per_stream[f"{cid}/{name}"] = self.stats.per_stream.get(f"{cid}/{name}", 0) + 1
        return sample

    # -- coordinator status ------------------------------------------------------------------
    def _coord_loop(self) -> None:
        while not self._stop.is_set():
            self._coord_now.clear()
            try:
                # coord/status: answered for viewers too (coord/cmd is the operators')
                st = messages.call(self.z, self.keys.coord_status, "status", timeout=min(self.timeout, 5.0))
                self._safe(self.on_coord, st, "")
            except HandleError as exc:
                self._safe(self.on_coord, None, str(exc))
            self._coord_now.wait(self.coord_period_s)

    @staticmethod
    def _safe(fn, *args) -> None:
        try:
            fn(*args)
        except Exception:  # a viewer's bug must not end the feed
            log.exception("live view callback failed")
