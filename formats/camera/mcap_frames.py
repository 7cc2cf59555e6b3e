"""The MCAP file of a camera run: every frame's bytes as ``foxglove.CompressedImage``
(``foxglove.CompressedVideo`` for H.264).

Frames are collected into chunks, and a chunk is handed to the OS at least every
``flush_interval_s`` (1 s): a SIGKILL loses at most the last second. Pictures are
already compressed, so chunks are stored uncompressed. A message's ``log_time`` is
the frame's ``t_ns``, its ``publish_time`` the read time, its ``sequence`` the
device's frame counter (low 32 bits; the XML index keeps all 64). Header, clock
records, events and footer are metadata records holding JSON, as in every
recording's MCAP file.
"""

from __future__ import annotations

import json
import os
import threading
import time
import weakref

import numpy as np

from acq_common.errors import FormatError
from formats.base import write_all
from formats.crc import crc32
from formats.mcap import records
from formats.meta import ClockRecord, Event, Footer, StreamStats

from . import cdr
from .frames import CameraHeader, EncodedFrame

PROFILE = "ros2"
LIBRARY = "handle-acq-frames"  # names a camera recording at the start of the file (formats.detect_format)
META_HEADER, META_CLOCK, META_EVENT, META_FOOTER = ("handle.header", "handle.clock", "handle.event", "handle.footer")
MESSAGE_ENCODING = "cdr"
SCHEMA_ENCODING = "ros2msg"
FLUSH_INTERVAL_S = 1.0  # a chunk reaches the OS at least this often: what a crash can lose
CHUNK_BYTES = 8 << 20  # a chunk is also closed at this size


def topic(stream: str) -> str:
    return "/" + stream


class FramesMcapWriter:
    """Write encoded frames of a camera run to MCAP (thread-safe; a thread flushes every second)."""

    def __init__(self, path: str | os.PathLike, header: CameraHeader, *,
                 flush_interval_s: float = FLUSH_INTERVAL_S, background_flush: bool = True) -> None:
        self.path = os.fspath(path)
        self.header = header
        self.footer = Footer(streams={n: StreamStats() for n in header.streams})
        self._lock = threading.Lock()
        self._interval = float(flush_interval_s)
        self._f = open(self.path, "xb", buffering=0)
        self._pos = 0
        self._chunk = bytearray()
        self._entries: dict[int, list[tuple[int, int]]] = {}
        self._t0: int | None = None  # the open chunk's time range
        self._t1: int | None = None
        self._chunk_indexes: list[records.ChunkIndex] = []
        self._meta_index: list[tuple[int, int, str]] = []
        self._counts: dict[int, int] = {}
        self._closed = False
        self._opened = time.monotonic()  # when the open chunk got its first frame
        self._channels = {name: i + 1 for i, name in enumerate(header.streams)}
        texts = dict(cdr.schema_of(header.encoding(n)) for n in header.streams)  # CompressedImage, CompressedVideo
        schema_ids = {name: i + 1 for i, name in enumerate(texts)}
        self._schema = b"".join(records.schema_record(schema_ids[name], name, SCHEMA_ENCODING, text.encode())
                                for name, text in texts.items())
        self._schema_count = len(schema_ids)
        self._channel_recs = b"".join(
            records.channel_record(cid, schema_ids[cdr.schema_of(header.encoding(name))[0]], topic(name), MESSAGE_ENCODING,
                             {"stream": name, "encoding": header.encoding(name)})
            for name, cid in self._channels.items())
        self._emit(records.MAGIC + records.header_record(PROFILE, LIBRARY) + self._schema + self._channel_recs)
        self._metadata(META_HEADER, header.to_dict())
        self._stop = threading.Event()
        if background_flush:
            threading.Thread(target=_flush_loop, args=(weakref.ref(self), self._stop, self._interval),
                             name="mcap-frames-flush", daemon=True).start()

    # -- writing --------------------------------------------------------------
    def write(self, frame: EncodedFrame) -> None:
        """Append one frame (in time order per stream)."""
        cid = self._channels.get(frame.stream)
        if cid is None:
            raise FormatError(f"{self.path}: stream {frame.stream} is not in the header")
        msg = cdr.encode(frame.t_ns, frame.stream, frame.data, frame.encoding)
        rec = records.message_record(cid, frame.seq, frame.t_ns, frame.read_ns, msg)
        with self._lock:
            self._check_open()
            if not self._chunk:
                self._opened = time.monotonic()
            self._entries.setdefault(cid, []).append((frame.t_ns, len(self._chunk)))
            self._chunk += rec
            self._t0 = frame.t_ns if self._t0 is None else min(self._t0, frame.t_ns)
            self._t1 = frame.t_ns if self._t1 is None else max(self._t1, frame.t_ns)
            self._counts[cid] = self._counts.get(cid, 0) + 1
            self.footer.streams[frame.stream].add(frame.t_ns, frame.t_ns, 1)
            if len(self._chunk) >= CHUNK_BYTES:
                self._close_chunk()

    def write_block(self, block) -> None:
        """Append the frames of an :class:`~formats.camera.frames.EncodedBlock` (a recorder's cut)."""
        for f in block.frames:
            self.write(f)

    def add_clock(self, record: ClockRecord) -> None:
        with self._lock:
            self._check_open()
            self._close_chunk()
            self._metadata(META_CLOCK, record.to_dict())

    def add_event(self, event: Event) -> None:
        with self._lock:
            self._check_open()
            self._close_chunk()
            self._metadata(META_EVENT, event.to_dict())
            self.footer.events += 1

    def flush(self) -> None:
        """Hand the open chunk to the OS now."""
        with self._lock:
            if not self._closed:
                self._close_chunk()

    def flush_if_due(self) -> None:
        """Close the open chunk once it is ``flush_interval_s`` old (for a writer without its thread)."""
        with self._lock:
            if not self._closed and self._chunk and time.monotonic() - self._opened >= self._interval:
                self._close_chunk()

    def drop_buffered(self) -> None:
        """Forget the open chunk (a failed write lost it)."""
        with self._lock:
            self._chunk.clear()
            self._entries.clear()
            self._t0 = self._t1 = None

    def close(self, *, dropped: int = 0, parse_errors: int = 0, closed: str = "clean", reason: str = "",
              rejected: dict[str, int] | None = None) -> None:
        """Write the footer, the summary (chunk indexes, statistics) and close. Idempotent."""
        with self._lock:
            if self._closed:
                return
            self._stop.set()
            try:
                self._close_chunk()
                self.footer.dropped, self.footer.parse_errors = dropped, parse_errors
                self.footer.rejected = {k: int(v) for k, v in (rejected or {}).items() if v}
                self.footer.closed, self.footer.reason = closed, reason
                self._metadata(META_FOOTER, self.footer.to_dict())
                self._emit(records.data_end_record(0))
                self._summary()
            finally:
                self._closed = True
                self._f.close()

    def __enter__(self) -> FramesMcapWriter:
        return self

    def __exit__(self, *exc) -> None:
        self.close(closed="clean" if exc[0] is None else "error")

    # -- internals ------------------------------------------------------------
    def _check_open(self) -> None:
        if self._closed:
            raise FormatError(f"{self.path}: writer is closed")

    def _emit(self, data: bytes) -> None:
        write_all(self._f, data)
        self._pos += len(data)

    def _metadata(self, name: str, obj: dict) -> None:
        rec = records.metadata_record(name, {"json": json.dumps(obj, default=str)})
        self._meta_index.append((self._pos, len(rec), name))
        self._emit(rec)

    def _close_chunk(self) -> None:
        if not self._chunk:
            return
        data = bytes(self._chunk)
        t0, t1 = self._t0, self._t1
        assert t0 is not None and t1 is not None, "a chunk's frames set its time range"
        chunk = records.chunk_record(t0, t1, len(data), crc32(data), "", data)
        start = self._pos
        indexes, offsets, at = [], {}, start + len(chunk)
        for cid, entries in sorted(self._entries.items()):
            rec = records.message_index_record(cid, np.array(entries, dtype=records.MESSAGE_INDEX_ENTRY))
            offsets[cid] = at
            at += len(rec)
            indexes.append(rec)
        self._emit(chunk + b"".join(indexes))
        self._chunk_indexes.append(records.ChunkIndex(t0, t1, start, len(chunk), offsets,
                                                at - start - len(chunk), "", len(data), len(data)))
        self._chunk.clear()
        self._entries.clear()
        self._t0 = self._t1 = None

    def _summary(self) -> None:
        summary_start = self._pos
        stats = records.Statistics(
            message_count=sum(self._counts.values()), schema_count=self._schema_count, channel_count=len(self._channels),
            metadata_count=len(self._meta_index), chunk_count=len(self._chunk_indexes),
            message_start_time=min((c.message_start_time for c in self._chunk_indexes), default=0),
            message_end_time=max((c.message_end_time for c in self._chunk_indexes), default=0),
            channel_message_counts=dict(self._counts))
        groups = [(records.OP_SCHEMA, self._schema), (records.OP_CHANNEL, self._channel_recs),
                  (records.OP_STATISTICS, records.statistics_record(stats)),
                  (records.OP_METADATA_INDEX, b"".join(records.metadata_index_record(*m) for m in self._meta_index)),
                  (records.OP_CHUNK_INDEX, b"".join(records.chunk_index_record(c) for c in self._chunk_indexes))]
        summary, offsets = bytearray(), []
        for opcode, data in groups:
            if data:
                offsets.append(records.summary_offset_record(opcode, summary_start + len(summary), len(data)))
                summary += data
        offset_start = summary_start + len(summary)
        summary += b"".join(offsets)
        head = records.footer_body_head(summary_start, offset_start)
        crc = crc32(head, crc32(bytes(summary))) & 0xFFFFFFFF
        self._emit(bytes(summary) + head + crc.to_bytes(4, "little") + records.MAGIC)


def _flush_loop(ref: weakref.ref[FramesMcapWriter], stop: threading.Event, interval: float) -> None:
    while not stop.wait(interval / 2):
        w = ref()
        if w is None:
            return
        try:
            w.flush()
        except (OSError, FormatError):
            return  # the next write reports the same error to its caller
        del w
