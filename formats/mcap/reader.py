"""MCAP reader: whole chunks decoded with numpy, damage reported with file and offset.

The file is memory-mapped and scanned record by record (see
:mod:`formats.mcap.scan`); ``blocks()`` then decompresses one chunk at a time
and views its message records as a structured array (every message of a
stream has the same layout, :mod:`formats.mcap.ros2_messages`), so no Python code
runs per message. Chunks that mix channels (other writers) are split by
channel first.
"""

from __future__ import annotations

import mmap
import os
from collections import deque
from collections.abc import Iterator
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass, field

import numpy as np

from acq_common.errors import (
    ChunkError,
    CorruptRecordingError,
    FormatError,
    TruncatedRecordingError,
    UnknownStreamError,
)
from formats.base import RecordingReader
from formats.catalog import known_stream
from formats.frames import FrameBlock
from formats.memory import empty_array
from formats.meta import ClockRecord, Event, Footer, Header
from formats.recording import Recording, StreamData
from formats.source_streams import declare_from_config

from . import records
from .chunks import decompress, split_records
from .messages import EVENTS_SCHEMA, EVENTS_TOPIC, META_CLOCK, META_EVENT, META_FOOTER, META_HEADER, record_dtype
from .ros2_messages import CdrLayout, layout
from .scan import ChunkEntry, Damage, MetadataEntry, Scan, crc_problems, scan
from .seq import SeqState

_WORKERS = 2
_AHEAD = 4  # chunks decompressed ahead of the one being decoded


@dataclass
class _Stream:
    name: str
    layout: CdrLayout
    dtype: np.dtype
    seq: SeqState = field(default_factory=SeqState)


class McapReader(RecordingReader):
    """Read a recording written by :class:`~formats.mcap.writer.McapWriter`.

    ``strict=True`` raises :class:`TruncatedRecordingError` for a file cut
    before its summary and :class:`CorruptRecordingError` for damage, both
    naming the file and byte offset. ``strict=False`` imports every intact
    chunk and lists what was lost in ``problems``.
    """

    format = "mcap"

    def __init__(self, path: str | os.PathLike, *, strict: bool = True) -> None:
        super().__init__(path, strict=strict)
        self._mm: mmap.mmap | None = None
        try:
            self._file = open(self.path, "rb")
        except OSError as exc:
            raise FormatError(f"{self.path}: cannot open: {exc.strerror}") from exc
        try:
            self._open()
        except BaseException:
            self.close()
            raise

    def _open(self) -> None:
        size = os.fstat(self._file.fileno()).st_size
        if size == 0:
            raise TruncatedRecordingError("file is empty", path=self.path, position=0)
        self._mm = mmap.mmap(self._file.fileno(), 0, access=mmap.ACCESS_READ)
        self._scan = sc = scan(self._mm, size)
        if sc.footer is None and sc.truncated is None and (not sc.damage or sc.damage[-1].end is not None):
            sc.damage.append(Damage(size, "file ends after a complete record", True))
        if sc.damage and not sc.channels and not sc.metadata:  # nothing readable at all
            d = sc.damage[0]
            error = TruncatedRecordingError if d.truncated else CorruptRecordingError
            raise error(f"{d.message}; nothing to import", path=self.path, position=d.offset)
        for d in sc.damage:
            self._damage(d)
        self._declare_source_streams()
        self._streams = self._channel_streams()
        self._header = self._read_header()
        self._read_clock_and_footer()

    # -- damage -------------------------------------------------------------
    def _damage(self, d: Damage) -> None:
        if d.truncated:
            msg = f"{d.message}; the recording has no summary or footer (cut short, e.g. by a crash)"
            if self.strict:
                raise TruncatedRecordingError(msg, path=self.path, position=d.offset)
            self.problems.append(f"{self.path}: truncated at byte {d.offset}: {msg}; every complete chunk before it is imported")
            return
        if self.strict:
            raise CorruptRecordingError(d.message, path=self.path, position=d.offset)
        if d.end is None:
            self.problems.append(f"{self.path}: damaged from byte {d.offset} to the end: {d.message}; the rest is lost")
        else:
            lost = self._lost_chunks(d.offset, d.end)
            self.problems.append(
                f"{self.path}: damaged bytes {d.offset}..{d.end}: {d.message}; skipped{lost}, reading on at byte {d.end}"
            )

    def _lost_chunks(self, start: int, end: int) -> str:
        lost = [ci for ci in self._scan.chunk_indexes if start <= ci.chunk_start_offset < end]
        if not lost:
            return ""
        spans = ", ".join(f"t_ns {ci.message_start_time}..{ci.message_end_time}" for ci in lost)
        return f" ({len(lost)} chunk(s) lost: {spans})"

    def _problem(self, offset: int, message: str, *, lost: str = "") -> None:
        """Raise (strict) or note a problem; ``lost`` says what a non-strict read skipped."""
        if self.strict:
            held = f"; the chunk held{lost}" if lost else ""
            raise CorruptRecordingError(message + held, path=self.path, position=offset)
        skipped = f"; skipped{lost}" if lost else ""
        self.problems.append(f"{self.path}: at byte {offset}: {message}{skipped}")

    # -- metadata -----------------------------------------------------------
    def _channel_streams(self) -> dict[int, _Stream]:
        out: dict[int, _Stream] = {}
        for ch in self._scan.channels.values():
            name = ch.metadata.get("stream", ch.topic.lstrip("/"))
            schema = self._scan.schemas.get(ch.schema_id)
            if ch.topic == EVENTS_TOPIC and schema is not None and schema.name == EVENTS_SCHEMA:
                continue  # the viewers' copy of the events; the handle.event records are read instead
            if not known_stream(name):
                self._problem(0, f"channel {ch.id} ({ch.topic}) is not a catalog stream; its messages are skipped")
                continue
            lay = layout(name)
            if schema is None or schema.name != lay.schema_name or ch.message_encoding != "cdr":
                got = schema.name if schema else f"missing schema {ch.schema_id}"
                self._problem(0, f"channel {ch.topic}: expected {lay.schema_name} in cdr, found {got} in {ch.message_encoding}")
                continue
            out[ch.id] = _Stream(name, lay, record_dtype(lay))
        return out

    def _declare_source_streams(self) -> None:
        """A source device's stream layouts, from the header, before its channels are matched."""
        for entry in self._scan.metadata:
            if entry.name == META_HEADER:
                obj = self._meta_json(entry)
                try:
                    declare_from_config((obj or {}).get("config") if isinstance((obj or {}).get("config"), dict) else None)
                except UnknownStreamError as exc:
                    self._problem(entry.offset, f"{META_HEADER}: {exc}")
                return

    def _meta_json(self, entry) -> dict | None:
        try:
            obj = entry.json()
            if not isinstance(obj, dict):
                raise ValueError("not a JSON object")
            return obj
        except (KeyError, ValueError) as exc:
            self._problem(entry.offset, f"metadata record {entry.name} does not hold a JSON object: {exc}")
            return None

    def _read_header(self) -> Header:
        for entry in self._scan.metadata:
            if entry.name == META_HEADER:
                obj = self._meta_json(entry)
                if obj is not None:
                    try:
                        return Header.from_dict(obj)
                    except (TypeError, ValueError) as exc:
                        self._problem(entry.offset, f"{META_HEADER} is not a valid header: {exc}")
                break
        names = [s.name for s in self._streams.values()]
        cut = self._scan.truncated
        if cut is not None and not names:
            raise TruncatedRecordingError(
                f"file ends before its {META_HEADER} metadata record; nothing to import", path=self.path, position=cut.offset
            )
        if self.strict or not names:
            raise CorruptRecordingError(f"no usable {META_HEADER} metadata record", path=self.path, position=8)
        self.problems.append(f"{self.path}: no usable {META_HEADER} metadata record; header rebuilt from the channels")
        return Header(device=names[0].split("/", 1)[0], streams=names)

    def _read_clock_and_footer(self) -> None:
        for entry in self._scan.metadata:
            if entry.name == META_CLOCK:
                obj = self._meta_json(entry)
                if obj is not None:
                    try:
                        self.clock.append(ClockRecord.from_dict(obj))
                    except (TypeError, ValueError) as exc:
                        self._problem(entry.offset, f"{META_CLOCK} is not a valid clock record: {exc}")
            elif entry.name == META_EVENT:
                obj = self._meta_json(entry)
                if obj is not None:
                    try:
                        self.events.append(Event.from_dict(obj))
                    except (TypeError, ValueError) as exc:
                        self._problem(entry.offset, f"{META_EVENT} is not a valid event: {exc}")
            elif entry.name == META_FOOTER:
                obj = self._meta_json(entry)
                if obj is not None:
                    try:
                        self.footer = Footer.from_dict(obj)
                    except (TypeError, ValueError) as exc:
                        self._problem(entry.offset, f"{META_FOOTER} is not a valid footer: {exc}")
        if self.footer is None and not self.problems and not self.strict:
            self.problems.append(f"{self.path}: no {META_FOOTER} metadata record")

    @property
    def header(self) -> Header:
        return self._header

    @property
    def scan(self) -> Scan:
        """The structural scan of the file (records, offsets, summary)."""
        return self._scan

    # -- samples ------------------------------------------------------------
    def blocks(self) -> Iterator[FrameBlock]:
        for st, rec in self._records():
            yield FrameBlock(st.name, rec["log_time"].astype(np.int64), st.seq.unwrap(rec["sequence"]), st.layout.extract(rec),
                             rec["publish_time"].astype(np.int64))

    def load(self) -> Recording:
        """Read the whole file; with summary statistics the arrays are filled in place (no concatenation).

        With message indexes too, every chunk's place in the arrays is known before it is read:
        the worker threads then decompress, check and copy whole chunks in parallel, and this
        thread only rebuilds the 64-bit sequence numbers. Anything unusual (damage, a count that
        does not match its index, sequence rebases) reads chunk by chunk instead."""
        stats = self._scan.statistics
        if stats is None or self._scan.damage:
            return super().load()
        out = self._allocate(stats)
        places = self._places(stats)
        if places is not None and self._fill_parallel(out, places):
            return self._recording(out)
        filled = dict.fromkeys(out, 0)
        for st, rec in self._records():
            data, i, n = out[st.name], filled[st.name], len(rec)
            assert data.t_read_ns is not None, "_allocate gives every stream its read times"
            if i + n > len(data):
                raise CorruptRecordingError(f"{st.name}: more messages than the summary statistics say", path=self.path)
            data.t_ns[i : i + n] = rec["log_time"]
            data.t_read_ns[i : i + n] = rec["publish_time"]  # the read time (older files: the same as log_time)
            data.seq[i : i + n] = st.seq.unwrap(rec["sequence"])
            st.layout.extract(rec, out=data.values[i : i + n])
            filled[st.name] = i + n
        for name, n in filled.items():
            data = out[name]
            if n != len(data):  # chunks were skipped (non-strict)
                out[name] = StreamData(name, data.t_ns[:n], data.seq[:n], data.values[:n], data.read_ns[:n])
        return self._recording(out)

    def _allocate(self, stats: records.Statistics) -> dict[str, StreamData]:
        out = {}
        for cid, st in self._streams.items():
            n = stats.channel_message_counts.get(cid, 0)
            spec = st.layout.stream
            out[st.name] = StreamData(st.name, empty_array((n,), np.int64), empty_array((n,), np.int64),
                                      empty_array((n, *spec.shape), spec.dtype), empty_array((n,), np.int64))
        return out

    def _recording(self, out: dict[str, StreamData]) -> Recording:
        for name in self.header.streams:
            if name not in out:
                out[name] = StreamData.concat(name, [])
        return Recording(self.path, self.format, self.header, self.clock, self.footer, out, list(self.problems),
                         events=self.events)

    # -- parallel fill ------------------------------------------------------
    def _places(self, stats: records.Statistics) -> list[dict[int, tuple[int, int]]] | None:
        """Per chunk, channel -> (first row, rows) in the output, from the message indexes;
        None when they do not add up to the statistics or a chunk rebases a sequence."""
        places, filled = [], dict.fromkeys(self._streams, 0)
        for entry in self._scan.chunks:
            if entry.seq_base is not None or not entry.index:
                return None
            here = {}
            for cid, entries in entry.index.items():
                if cid in filled and len(entries):
                    here[cid] = (filled[cid], len(entries))
                    filled[cid] += len(entries)
            places.append(here)
        if any(n != stats.channel_message_counts.get(cid, 0) for cid, n in filled.items()):
            return None
        return places

    def _fill_parallel(self, out: dict[str, StreamData], places: list[dict[int, tuple[int, int]]]) -> bool:
        """Fill ``out`` chunk by chunk in the worker threads; False (nothing reported) if a chunk
        does not decode or holds other counts than its index says: the caller reads it again."""
        self._map()
        low = {cid: np.empty(len(out[st.name]), np.uint32) for cid, st in self._streams.items()}
        with ThreadPoolExecutor(max_workers=_WORKERS + 1, thread_name_prefix="mcap-fill") as pool:
            crcs = pool.submit(crc_problems, self._mm, self._scan)
            jobs = [pool.submit(self._fill_chunk, entry, here, out, low)
                    for entry, here in zip(self._scan.chunks, places)]
            if not all(job.result() for job in jobs):
                crcs.result()
                return False
            problems = crcs.result()
        for problem in problems:
            self._problem(0, problem + ": the file changed after it was written")
        if self._scan.loose_messages:
            self._problem(8, f"{self._scan.loose_messages} message record(s) outside chunks were not read")
        for cid, st in self._streams.items():
            st.seq = SeqState()
            out[st.name].seq[:] = st.seq.unwrap(low[cid])
        self.close()
        return True

    def _fill_chunk(self, entry: ChunkEntry, here: dict[int, tuple[int, int]], out: dict[str, StreamData],
                    low: dict[int, np.ndarray]) -> bool:
        """Decompress, check and copy one chunk into its rows (a worker thread; numpy copies release the GIL)."""
        try:
            parts = split_records(decompress(self._mm, entry.head), self._streams)
        except ChunkError:
            return False
        seen = 0
        for cid, rec in parts:
            st = self._streams.get(cid)
            if st is None or len(rec) == 0:
                continue
            i, n = here.get(cid, (0, -1))
            if len(rec) != n:
                return False
            data = out[st.name]
            assert data.t_read_ns is not None, "_allocate gives every stream its read times"
            data.t_ns[i : i + n] = rec["log_time"]
            data.t_read_ns[i : i + n] = rec["publish_time"]
            low[cid][i : i + n] = rec["sequence"]
            st.layout.extract(rec, out=data.values[i : i + n])
            seen += 1
        return seen == len(here)

    def _records(self) -> Iterator[tuple[_Stream, np.ndarray]]:
        """(stream, message records) of every intact chunk, in file order."""
        counts: dict[int, int] = {}
        for st in self._streams.values():
            st.seq = SeqState()
        self._map()
        # The file-level CRCs (data section, summary) cover what chunk CRCs do not: schemas,
        # channels, metadata (header, clock records, events, footer). zlib releases the GIL.
        crc_pool = ThreadPoolExecutor(max_workers=1, thread_name_prefix="mcap-crc")
        crcs = crc_pool.submit(crc_problems, self._mm, self._scan)
        try:
            yield from self._chunk_records(counts)
        finally:
            problems = crcs.result()
            crc_pool.shutdown()
        skipped = self._skipped_chunks
        if not skipped and not self._scan.damage:  # damage found already explains a mismatch
            for problem in problems:
                self._problem(0, problem + ": the file changed after it was written")
        if self._scan.loose_messages:
            self._problem(8, f"{self._scan.loose_messages} message record(s) outside chunks were not read")
        self._check_counts(counts, skipped)
        self.close()

    def _chunk_records(self, counts: dict[int, int]) -> Iterator[tuple[_Stream, np.ndarray]]:
        self._skipped_chunks = skipped = 0
        for entry, result in self._prefetch(self._scan.chunks):
            try:
                if isinstance(result, ChunkError):
                    raise result
                parts = split_records(result, self._streams)
            except ChunkError as exc:
                skipped += 1
                self._problem(entry.offset, f"chunk damaged: {exc}", lost=self._chunk_loss(entry))
                continue
            for cid, rec in parts:
                st = self._streams.get(cid)
                if st is None or len(rec) == 0:
                    continue
                if entry.seq_base is not None:
                    self._rebase(cid, st, entry.seq_base)
                counts[cid] = counts.get(cid, 0) + len(rec)
                yield st, rec
        self._skipped_chunks = skipped

    def _rebase(self, cid: int, st: _Stream, seq_base: MetadataEntry) -> None:
        """Apply the handle.seq_base record written right before this chunk."""
        obj = self._meta_json(seq_base)
        if obj is None or not isinstance(obj.get("seq"), int):
            self._problem(seq_base.offset, "handle.seq_base record without an integer seq")
            return
        if obj.get("channel", cid) == cid:
            st.seq.rebase(obj["seq"])

    def _prefetch(self, chunks: list[ChunkEntry]) -> Iterator[tuple[ChunkEntry, bytes | ChunkError]]:
        """Decompress and CRC-check chunks ahead in worker threads (the codecs release the GIL)."""
        if len(chunks) < 2:
            for entry in chunks:
                yield entry, self._checked(entry)
            return
        pool = ThreadPoolExecutor(max_workers=_WORKERS, thread_name_prefix="mcap-read")
        try:
            pending: deque = deque()
            it = iter(chunks)
            for entry in it:
                pending.append((entry, pool.submit(self._checked, entry)))
                if len(pending) >= _AHEAD:
                    break
            while pending:
                entry, fut = pending.popleft()
                nxt = next(it, None)
                if nxt is not None:
                    pending.append((nxt, pool.submit(self._checked, nxt)))
                yield entry, fut.result()
        finally:
            pool.shutdown(wait=True, cancel_futures=True)

    def _checked(self, entry: ChunkEntry) -> bytes | ChunkError:
        try:
            return decompress(self._mm, entry.head)
        except ChunkError as exc:
            return exc

    def _map(self) -> None:
        if self._mm is None:
            self._file = open(self.path, "rb")
            self._mm = mmap.mmap(self._file.fileno(), 0, access=mmap.ACCESS_READ)

    def _chunk_loss(self, entry: ChunkEntry) -> str:
        h = entry.head
        n = sum(len(v) for v in entry.index.values())
        count = f"{n} messages, " if entry.index else ""
        return f" ({count}t_ns {h.message_start_time}..{h.message_end_time})"

    def _check_counts(self, counts: dict[int, int], skipped: int) -> None:
        st = self._scan.statistics
        if st is None or skipped or any(not d.truncated for d in self._scan.damage):
            return
        for cid, expected in st.channel_message_counts.items():
            if cid in self._streams and counts.get(cid, 0) != expected:
                self._problem(
                    0, f"channel {cid}: {counts.get(cid, 0)} messages read, the summary statistics say {expected}"
                )

    def close(self) -> None:
        mm, self._mm = self._mm, None
        if mm is not None:
            try:
                mm.close()
            except BufferError:
                pass  # a caller still holds a view; the map goes with it
        self._file.close()
