"""MCAP writer: one chunked, compressed, indexed file per client per run.

Layout written (see docs/format-mcap.md):

- magic, Header (profile ``ros2``), every Schema and Channel (outside chunks,
  before any message), Metadata ``handle.header``;
- Chunks, each holding messages of one channel only, so all of a chunk's
  message records have the same length and decode as one numpy array;
  each chunk is followed by its Message Index record. Metadata
  ``handle.clock`` records go between chunks when they happen;
- at close: Metadata ``handle.footer``, Data End (data CRC), the summary
  (schemas, channels, statistics, metadata and chunk indexes, summary
  offsets) and the Footer.

A chunk is closed when it reaches ``chunk_size`` bytes or when its first
message has waited ``flush_interval_s`` (a background thread makes sure of
that even if no more samples arrive); closed chunks go straight to the OS, so
a killed process leaves every older sample in complete chunks.
"""

from __future__ import annotations

import atexit
import json
import os
import threading
import time
import weakref
import zlib

import numpy as np
import zstandard  # the default codec: imported with the writer, not at the first file (a client opens it during a prepare)

from acq_common.errors import FormatError
from formats.base import RecordingWriter, write_all
from formats.frames import Frame, FrameBlock
from formats.meta import ClockRecord, Event, Footer, Header, StreamStats

from . import records
from .messages import (
    EVENTS_JSON_SCHEMA,
    EVENTS_SCHEMA,
    EVENTS_TOPIC,
    LIBRARY,
    MESSAGE_ENCODING,
    META_CLOCK,
    META_EVENT,
    META_FOOTER,
    META_HEADER,
    PROFILE,
    SCHEMA_ENCODING,
    Channel,
    channel_metadata,
    metadata_json,
    record_dtype,
)
from .ros2_messages import layout
from .seq import META_SEQ_BASE

_WARNING_KINDS = frozenset({"device_lost", "device_refused", "disk_error", "seq_reset", "time_jump", "stop_late"})
# Flush a chunk a little before its deadline so that scheduling delays on a
# loaded machine do not push the oldest sample past ``flush_interval_s``.
_FLUSH_MARGIN = 0.8
ZSTD_LEVEL = -1


class McapWriter(RecordingWriter):
    """Write a recording as MCAP (ros2msg schemas, CDR messages).

    ``compression`` is ``"zstd"``, ``"lz4"`` or ``""`` (``compression_level``
    None: the codec's default here, zstd -1); ``chunk_size`` is the
    uncompressed size at which a chunk is closed; ``flush_interval_s`` the
    longest time a sample waits in memory; ``fsync`` also asks the OS to
    write closed chunks to the disk (power-loss safety, costs disk syncs).
    ``background_flush=False``: no thread of its own closes the chunks that are
    due; the owner calls :meth:`flush_if_due` often enough (a recording client's
    writer thread does, at every wake-up, and hundreds of clients on one machine
    had two such threads each).
    """

    suffix = ".mcap"

    def __init__(
        self,
        path: str | os.PathLike,
        header: Header,
        *,
        compression: str = "zstd",
        chunk_size: int = 1 << 20,
        flush_interval_s: float = 1.0,
        compression_level: int | None = None,
        fsync: bool = False,
        background_flush: bool = True,
    ) -> None:
        super().__init__(path, header)
        if compression not in records.COMPRESSIONS:
            raise FormatError(f"{self.path}: unknown MCAP compression {compression!r}; use one of {records.COMPRESSIONS}")
        if chunk_size <= 0 or flush_interval_s <= 0:
            raise ValueError("chunk_size and flush_interval_s must be positive")
        self.compression = compression
        self.chunk_size = int(chunk_size)
        self.flush_interval_s = float(flush_interval_s)
        self._fsync = fsync
        self._compress = _compressor(compression, compression_level)
        self._lock = threading.RLock()
        self._wake = threading.Condition(self._lock)
        self._pos = 0
        self._crc = 0
        self._schemas: list[bytes] = []
        self._channel_recs: list[bytes] = []
        # the summary's indexes, kept as their records: a run of hours closes a chunk a second
        self._chunk_index = bytearray()
        self._chunk_count = 0
        self._metadata_index = bytearray()
        self._metadata_count = 0
        self._t_min: int | None = None
        self._t_max: int | None = None
        self._events_channel = 0
        self._event_count = 0
        try:
            self._f = open(self.path, "wb", buffering=0)
        except OSError as exc:
            raise FormatError(f"{self.path}: cannot create: {exc.strerror}") from exc
        try:
            self._channels = self._register(header)
            self._start()
        except BaseException:
            self._f.close()
            raise
        self._flusher = None
        if background_flush:
            self._flusher = threading.Thread(target=self._flush_loop, name=f"mcap-flush {self.path}", daemon=True)
            self._flusher.start()
        _OPEN.add(self)

    # -- setup --------------------------------------------------------------
    def _register(self, header: Header) -> dict[str, Channel]:
        channels: dict[str, Channel] = {}
        schema_ids: dict[tuple[str, str], int] = {}
        for name in header.streams:
            lay = layout(name)
            key = (lay.schema_name, lay.schema_text)
            if key not in schema_ids:
                schema_ids[key] = len(schema_ids) + 1
                self._schemas.append(
                    records.schema_record(schema_ids[key], lay.schema_name, SCHEMA_ENCODING, lay.schema_text.encode())
                )
            cid = len(channels) + 1
            self._channel_recs.append(
                records.channel_record(cid, schema_ids[key], "/" + name, MESSAGE_ENCODING, channel_metadata(lay))
            )
            dt = record_dtype(lay)
            template = np.zeros(1, dtype=dt)
            raw = template.view(np.uint8)
            raw[records.RECORD_PREFIX + records.MESSAGE_FIXED :] = np.frombuffer(lay.template, np.uint8)
            template["opcode"] = records.OP_MESSAGE
            template["length"] = dt.itemsize - records.RECORD_PREFIX
            template["channel_id"] = cid
            ch = channels[name] = Channel(cid, name, lay, dt, raw.copy())
            ch.raw_template = raw.tobytes()
            base = records.RECORD_PREFIX + records.MESSAGE_FIXED
            ch.stamp_at = base + lay.stamp_offset
            only = lay.fields[0] if len(lay.fields) == 1 else None
            if only is not None and only.identity and base + only.offset + lay.stream.sample_nbytes == dt.itemsize:
                ch.copy_at = base + only.offset
            ch.pieces = [(base + f.offset, f) for f in lay.fields]
            ch.width = lay.stream.width
        schema_id = len(schema_ids) + 1
        self._schemas.append(records.schema_record(schema_id, EVENTS_SCHEMA, "jsonschema", EVENTS_JSON_SCHEMA))
        self._events_channel = len(channels) + 1
        self._channel_recs.append(records.channel_record(self._events_channel, schema_id, EVENTS_TOPIC, "json", {}))
        return channels

    def _start(self) -> None:
        self._emit(records.MAGIC + records.header_record(PROFILE, LIBRARY))
        self._emit(b"".join(self._schemas) + b"".join(self._channel_recs))
        self._emit_metadata(META_HEADER, self.header.to_dict())

    # -- low level ----------------------------------------------------------
    def _emit(self, data: bytes) -> int:
        """Append bytes to the file; returns their offset."""
        off = self._pos
        try:
            write_all(self._f, data)
        except OSError as exc:
            self._roll_back(off)
            raise FormatError(f"{self.path}: cannot write at byte {off}: {exc.strerror}") from exc
        self._crc = zlib.crc32(data, self._crc)
        self._pos += len(data)
        return off

    def _roll_back(self, offset: int) -> None:
        """Cut a part-written record off (a full disk stops a write part way): the file then
        always ends on a whole record, and a reader finds every record before it."""
        try:
            os.ftruncate(self._f.fileno(), offset)
            self._f.seek(offset)
        except OSError:
            pass  # not a regular file (e.g. /dev/full): the write error is what counts

    def _emit_metadata(self, name: str, obj: dict) -> None:
        rec = records.metadata_record(name, metadata_json(obj))
        off = self._emit(rec)
        self._metadata_index += records.metadata_index_record(off, len(rec), name)
        self._metadata_count += 1

    # -- RecordingWriter ----------------------------------------------------
    def _write_block(self, block: FrameBlock) -> None:
        if block.t_ns.min() < 0 or block.read_ns.min() < 0:
            raise FormatError(f"{self.path}: {block.stream}: negative t_ns cannot be an MCAP log time")
        ch = self._channels[block.stream]
        rec = ch.encode(block)
        per_chunk = max(1, self.chunk_size // ch.dtype.itemsize)
        with self._lock:
            i, n = 0, len(rec)
            while i < n:
                k = ch.seq.accept(block.seq[i:])
                if k == 0:  # the 32-bit sequence cannot carry this value: new chunk with a seq base
                    self._close_chunk(ch)
                    ch.base = int(block.seq[i])
                    ch.seq.rebase(ch.base)
                    k = ch.seq.accept(block.seq[i:])
                for j in range(i, i + k, per_chunk):
                    stop = min(j + per_chunk, i + k)
                    self._append(ch, rec[j:stop], block.t_ns[j:stop])
                i += k
            self._close_old(time.monotonic())

    def write(self, frame: Frame) -> None:
        """Write one frame (a fast path for live acquisition: no block is built)."""
        self._check_open()
        ch = self._channels.get(frame.stream)
        values = np.asarray(frame.values)
        t, seq, t_read = int(frame.t_ns), int(frame.seq), int(frame.read_ns)
        if ch is None or t < 0 or t_read < 0 or values.size != ch.width:
            return super().write(frame)  # raises the same errors as write_block
        raw = ch.encode_one(t, seq, values, t_read)
        with self._lock:
            if not ch.seq.accept_one(seq):
                return super().write(frame)  # needs a seq base: the block path handles it
            self._append(ch, raw, t)
            self._close_old(time.monotonic())
        stats = self.footer.streams.get(frame.stream)
        if stats is None:
            stats = self.footer.streams[frame.stream] = StreamStats()
        stats.add(t, t, 1)

    def _append(self, ch: Channel, raw: np.ndarray | bytearray, t: np.ndarray | int) -> None:
        """Add encoded records (an array, or one record's bytes and int time) to the open chunk."""
        part: bytes | bytearray
        if isinstance(raw, bytearray):
            one, size, part = True, len(raw), raw
        else:
            one, size, part = False, raw.nbytes, raw.tobytes()
        if ch.nbytes and ch.nbytes + size > self.chunk_size:
            self._close_chunk(ch)
        if not ch.parts:
            ch.opened = time.monotonic()
            self._wake.notify()
        ch.parts.append(part)
        ch.times.append(t)
        ch.single_times = ch.single_times and one
        ch.nbytes += size
        if ch.nbytes >= self.chunk_size:
            self._close_chunk(ch)

    def _write_clock(self, record: ClockRecord) -> None:
        with self._lock:
            self._emit_metadata(META_CLOCK, record.to_dict())

    def _write_event(self, event: Event) -> None:
        """The event as a metadata record and as a Log message in a chunk of its own, on disk at once."""
        with self._lock:
            self._emit_metadata(META_EVENT, event.to_dict())
            if event.t_ns >= 0:
                self._emit_event_message(event)
            self._sync()

    def _emit_event_message(self, event: Event) -> None:
        t = int(event.t_ns)
        log = {
            "timestamp": {"sec": t // 1_000_000_000, "nsec": t % 1_000_000_000},
            "level": 3 if event.kind in _WARNING_KINDS else 2,
            "message": f"{event.kind}: {event.text}" if event.text else event.kind,
            "name": self.header.client_id, "file": "", "line": 0,
            "kind": event.kind, "end_ns": event.end_ns, "stream": event.stream, "detail": event.detail,
        }
        data = records.message_record(self._events_channel, self._event_count, t, t, json.dumps(log).encode())
        chunk = records.chunk_record(t, t, len(data), zlib.crc32(data), "", data)
        idx = np.zeros(1, dtype=records.MESSAGE_INDEX_ENTRY)
        idx["log_time"] = t
        mindex = records.message_index_record(self._events_channel, idx)
        off = self._emit(chunk + mindex)
        self._index_chunk(records.ChunkIndex(t, t, off, len(chunk), {self._events_channel: off + len(chunk)},
                                             len(mindex), "", len(data), len(data)))
        self._t_min = t if self._t_min is None else min(self._t_min, t)
        self._t_max = t if self._t_max is None else max(self._t_max, t)
        self._event_count += 1

    def flush(self) -> None:
        """Close every open chunk and hand it to the OS."""
        with self._lock:
            if self._f.closed:
                return
            for ch in self._channels.values():
                self._close_chunk(ch)
            self._sync()

    def flush_if_due(self) -> None:
        """Close the chunks whose first message is about to be ``flush_interval_s`` old."""
        with self._lock:
            if not self._f.closed:
                self._close_old(time.monotonic())

    def _finish(self, footer: Footer) -> None:
        _OPEN.discard(self)
        with self._lock:
            self._wake.notify()
        if self._flusher is not None:
            self._flusher.join()
        with self._lock:
            try:
                for ch in self._channels.values():
                    self._close_chunk(ch)
                ending = self._pos
                try:
                    self._emit_metadata(META_FOOTER, footer.to_dict())
                    self._emit(records.data_end_record(self._crc))
                    self._write_summary()
                except FormatError:
                    self._roll_back(ending)  # a footer without its summary would claim a whole file
                    raise
                self._sync()
            finally:
                self._f.close()

    def drop_buffered(self) -> None:
        with self._lock:
            for ch in self._channels.values():
                ch.parts.clear()
                ch.times.clear()
                ch.single_times = True
                ch.nbytes = 0

    # -- chunks -------------------------------------------------------------
    def _close_chunk(self, ch: Channel) -> None:
        if not ch.parts:
            return
        data = b"".join(ch.parts)
        if ch.single_times:  # only single frames: a list of ints
            times = np.array(ch.times, dtype=np.int64)
        else:
            times = np.concatenate([np.atleast_1d(np.asarray(t, dtype=np.int64)) for t in ch.times])
        n = len(times)
        t0, t1 = int(times.min()), int(times.max())
        packed = self._compress(data)
        chunk = records.chunk_record(t0, t1, len(data), zlib.crc32(data), self.compression, packed)
        idx = np.empty(n, dtype=records.MESSAGE_INDEX_ENTRY)
        idx["log_time"] = times
        idx["offset"] = np.arange(n, dtype=np.uint64) * np.uint64(ch.dtype.itemsize)
        mindex = records.message_index_record(ch.id, idx)
        if ch.base is not None:
            self._emit_metadata(META_SEQ_BASE, {"stream": ch.stream, "channel": ch.id, "seq": ch.base})
            ch.base = None
        off = self._emit(chunk + mindex)
        self._index_chunk(records.ChunkIndex(t0, t1, off, len(chunk), {ch.id: off + len(chunk)}, len(mindex),
                                             self.compression, len(packed), len(data)))
        self._t_min = t0 if self._t_min is None else min(self._t_min, t0)
        self._t_max = t1 if self._t_max is None else max(self._t_max, t1)
        ch.count += n
        ch.parts.clear()
        ch.times.clear()
        ch.single_times = True
        ch.nbytes = 0

    def _index_chunk(self, ci: records.ChunkIndex) -> None:
        self._chunk_index += records.chunk_index_record(ci)
        self._chunk_count += 1

    def _close_old(self, now: float) -> None:
        deadline = now - self.flush_interval_s * _FLUSH_MARGIN
        closed = False
        for ch in self._channels.values():
            if ch.parts and ch.opened <= deadline:
                self._close_chunk(ch)
                closed = True
        if closed and self._fsync:
            self._sync()

    def _sync(self) -> None:
        if self._fsync:
            os.fsync(self._f.fileno())

    def _flush_loop(self) -> None:
        """Close chunks whose first message is about to be ``flush_interval_s`` old."""
        wait_max = self.flush_interval_s * _FLUSH_MARGIN
        with self._lock:
            while not self._closed:
                opened = [ch.opened for ch in self._channels.values() if ch.parts]
                timeout = wait_max if not opened else max(0.0, min(opened) + wait_max - time.monotonic())
                self._wake.wait(timeout)
                if self._closed or self._f.closed:
                    return
                try:
                    self._close_old(time.monotonic())
                except FormatError:
                    return  # the next write_block reports the same error to the caller

    # -- summary ------------------------------------------------------------
    def _write_summary(self) -> None:
        summary_start = self._pos
        groups: list[tuple[int, bytes]] = [
            (records.OP_SCHEMA, b"".join(self._schemas)),
            (records.OP_CHANNEL, b"".join(self._channel_recs)),
            (records.OP_STATISTICS, records.statistics_record(self._statistics())),
            (records.OP_METADATA_INDEX, bytes(self._metadata_index)),
            (records.OP_CHUNK_INDEX, bytes(self._chunk_index)),
        ]
        offsets = []
        summary = bytearray()
        for opcode, data in groups:
            if data:
                offsets.append(records.summary_offset_record(opcode, summary_start + len(summary), len(data)))
                summary += data
        summary_offset_start = summary_start + len(summary)
        summary += b"".join(offsets)
        head = records.footer_body_head(summary_start, summary_offset_start)
        crc = zlib.crc32(head, zlib.crc32(summary))
        self._emit(bytes(summary) + head + crc.to_bytes(4, "little") + records.MAGIC)

    def _statistics(self) -> records.Statistics:
        counts = {ch.id: ch.count for ch in self._channels.values() if ch.count}
        if self._event_count:
            counts[self._events_channel] = self._event_count
        return records.Statistics(
            message_count=sum(counts.values()),
            schema_count=len(self._schemas),
            channel_count=len(self._channel_recs),
            metadata_count=self._metadata_count,
            chunk_count=self._chunk_count,
            message_start_time=self._t_min or 0,
            message_end_time=self._t_max or 0,
            channel_message_counts=counts,
        )


_OPEN: "weakref.WeakSet[McapWriter]" = weakref.WeakSet()


@atexit.register
def _flush_open_writers() -> None:
    """A writer left open at interpreter exit: its buffered chunks still reach the file."""
    for w in list(_OPEN):
        try:
            w.flush()
        except FormatError:
            pass



def _compressor(name: str, level: int | None):
    """The compress function of a codec. zstd defaults to level -1 (its fast mode): on noisy
    tactile data about 12 % larger than level 1, and about 3x faster to decompress."""
    if name == "zstd":
        return zstandard.ZstdCompressor(level=ZSTD_LEVEL if level is None else level).compress
    if name == "lz4":
        import lz4.frame

        return lambda data: lz4.frame.compress(data, compression_level=level or 0)
    return bytes
