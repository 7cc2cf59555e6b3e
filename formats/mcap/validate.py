"""Deep check of an MCAP recording: CRCs, structure, indexes, statistics, metadata."""

from __future__ import annotations

import mmap
import os

import numpy as np

from formats.catalog import known_stream
from formats.crc import crc32
from formats.meta import ClockRecord, Event, Footer, Header
from formats.source_streams import declare_from_config

from . import records
from .messages import EVENTS_SCHEMA, EVENTS_TOPIC, META_CLOCK, META_EVENT, META_FOOTER, META_HEADER
from .ros2_messages import layout
from .scan import MetadataEntry, Scan, crc_problems, scan


def validate(path: str | os.PathLike) -> list[str]:
    """Every problem found in the file at ``path``; an empty list means it is valid."""
    path = os.fspath(path)
    try:
        with open(path, "rb") as f:
            size = os.fstat(f.fileno()).st_size
            if size == 0:
                return [f"{path}: file is empty"]
            with mmap.mmap(f.fileno(), 0, access=mmap.ACCESS_READ) as mm:
                return [f"{path}: {p}" for p in _Validator(mm, size).run()]
    except OSError as exc:
        return [f"{path}: cannot open: {exc.strerror}"]


class _Validator:
    def __init__(self, buf, size: int) -> None:
        self.buf = buf
        self.size = size
        self.out: list[str] = []
        self.sc: Scan = scan(buf, size)

    def run(self) -> list[str]:
        sc = self.sc
        for d in sc.damage:
            self.out.append(f"{'truncated' if d.truncated else 'damage'} at byte {d.offset}: {d.message}")
        if sc.damage and sc.damage[0].offset == 0 and not sc.chunks:
            return self.out
        self._declare_source_streams()
        self._structure()
        self._crcs()
        counts = self._chunks()
        self._summary(counts)
        self._metadata()
        return self.out

    def _declare_source_streams(self) -> None:
        """A source device's stream layouts come from the header: declared before channels are checked."""
        for entry in self.sc.metadata:
            if entry.name == META_HEADER:
                try:
                    obj = entry.json()
                    declare_from_config(obj.get("config") if isinstance(obj, dict) else None)
                except (KeyError, ValueError, AttributeError) as exc:
                    self.out.append(f"{META_HEADER}: source streams not declared: {exc}")
                return

    def _structure(self) -> None:
        sc = self.sc
        if sc.profile != "ros2":
            self.out.append(f"header record profile is {sc.profile!r}, expected 'ros2'")
        for ch in sc.channels.values():
            schema = sc.schemas.get(ch.schema_id)
            name = ch.metadata.get("stream", ch.topic.lstrip("/"))
            if schema is None:
                self.out.append(f"channel {ch.id} ({ch.topic}) refers to missing schema {ch.schema_id}")
                continue
            if ch.topic == EVENTS_TOPIC:
                if (schema.name, schema.encoding, ch.message_encoding) != (EVENTS_SCHEMA, "jsonschema", "json"):
                    self.out.append(f"channel {ch.topic}: {schema.name} in {schema.encoding}/{ch.message_encoding}, "
                                    f"expected {EVENTS_SCHEMA} in jsonschema/json")
                continue
            if schema.encoding != "ros2msg" or ch.message_encoding != "cdr":
                self.out.append(f"channel {ch.topic}: encodings {schema.encoding}/{ch.message_encoding}, expected ros2msg/cdr")
            if not known_stream(name):
                self.out.append(f"channel {ch.topic} is not a catalog stream")
            elif schema.name != layout(name).schema_name:
                self.out.append(f"channel {ch.topic}: schema {schema.name}, expected {layout(name).schema_name}")
        if sc.data_end is None:
            self.out.append("no Data End record")
        if sc.footer is None:
            self.out.append("no Footer record")
        if sc.loose_messages:
            self.out.append(f"{sc.loose_messages} message records outside chunks")

    def _crcs(self) -> None:
        sc = self.sc
        self.out.extend(crc_problems(self.buf, sc))
        if sc.footer is not None and sc.footer_offset is not None:
            _, offset_start, _ = sc.footer
            if offset_start and not sc.summary_offsets:
                self.out.append("footer points to summary offsets, none found")

    def _chunks(self) -> dict[int, int]:
        counts: dict[int, int] = {}
        for entry in self.sc.chunks:
            try:
                found = _check_chunk(self.buf, entry)
            except records.RecordError as exc:
                self.out.append(f"chunk at byte {entry.offset}: {exc}")
                continue
            for cid, times in found.items():
                counts[cid] = counts.get(cid, 0) + len(times)
                if cid not in self.sc.channels:
                    self.out.append(f"chunk at byte {entry.offset}: messages of unknown channel {cid}")
                idx = entry.index.get(cid)
                if idx is None:
                    self.out.append(f"chunk at byte {entry.offset}: no message index for channel {cid}")
                elif len(idx) != len(times) or not np.array_equal(np.sort(idx["log_time"]), np.sort(times)):
                    self.out.append(f"chunk at byte {entry.offset}: message index of channel {cid} does not match")
        return counts

    def _summary(self, counts: dict[int, int]) -> None:
        sc = self.sc
        st = sc.statistics
        if st is None:
            self.out.append("no Statistics record in the summary")
            return
        if st.message_count != sum(counts.values()):
            self.out.append(f"statistics message_count {st.message_count}, chunks hold {sum(counts.values())}")
        if {k: v for k, v in st.channel_message_counts.items() if v} != {k: v for k, v in counts.items() if v}:
            self.out.append(f"statistics channel_message_counts {st.channel_message_counts} do not match chunks {counts}")
        if st.chunk_count != len(sc.chunks):
            self.out.append(f"statistics chunk_count {st.chunk_count}, file has {len(sc.chunks)}")
        if st.metadata_count != len(sc.metadata):
            self.out.append(f"statistics metadata_count {st.metadata_count}, file has {len(sc.metadata)}")
        if st.channel_count != len(sc.channels) or st.schema_count != len(sc.schemas):
            self.out.append("statistics schema/channel counts do not match the records")
        if sc.chunks:
            t0 = min(c.head.message_start_time for c in sc.chunks)
            t1 = max(c.head.message_end_time for c in sc.chunks)
            if (st.message_start_time, st.message_end_time) != (t0, t1):
                self.out.append("statistics message time range does not match the chunks")
        by_offset = {c.offset: c for c in sc.chunks}
        if len(sc.chunk_indexes) != len(sc.chunks):
            self.out.append(f"{len(sc.chunk_indexes)} chunk indexes for {len(sc.chunks)} chunks")
        for ci in sc.chunk_indexes:
            c = by_offset.get(ci.chunk_start_offset)
            if c is None or c.length != ci.chunk_length:
                self.out.append(f"chunk index points to byte {ci.chunk_start_offset}, where no such chunk is")
        meta_at = {m.offset: m for m in sc.metadata}
        if len(sc.metadata_indexes) != len(sc.metadata):
            self.out.append(f"{len(sc.metadata_indexes)} metadata indexes for {len(sc.metadata)} metadata records")
        for off, _length, name in sc.metadata_indexes:
            m = meta_at.get(off)
            if m is None or m.name != name:
                self.out.append(f"metadata index {name!r} points to byte {off}, where no such record is")

    def _metadata(self) -> None:
        names = [m.name for m in self.sc.metadata]
        for required in (META_HEADER, META_FOOTER):
            if names.count(required) != 1:
                self.out.append(f"{names.count(required)} {required} metadata records, expected 1")
        kinds = {META_HEADER: Header, META_FOOTER: Footer, META_CLOCK: ClockRecord, META_EVENT: Event}
        for m in self.sc.metadata:
            if m.name in kinds:
                _check_meta(m, kinds[m.name], self.out)


def _check_meta(m: MetadataEntry, kind, out: list[str]) -> None:
    try:
        kind.from_dict(m.json())
    except (KeyError, ValueError, TypeError, AttributeError) as exc:
        out.append(f"metadata {m.name} at byte {m.offset} is not a valid {kind.__name__}: {exc}")


def _check_chunk(buf, entry) -> dict[int, np.ndarray]:
    """Decompress and walk one chunk; returns channel -> log times of its messages."""
    head = entry.head
    raw = bytes(memoryview(buf)[head.records[0] : head.records[1]])
    try:
        if head.compression == "zstd":
            import zstandard

            data = zstandard.ZstdDecompressor().decompress(raw, max_output_size=head.uncompressed_size)
        elif head.compression == "lz4":
            import lz4.frame

            data = lz4.frame.decompress(raw)
        else:
            data = raw
    except Exception as exc:  # the codecs' own error types
        raise records.RecordError(f"cannot decompress: {exc}") from exc
    if len(data) != head.uncompressed_size:
        raise records.RecordError(f"uncompressed size {len(data)}, chunk says {head.uncompressed_size}")
    if head.uncompressed_crc and crc32(data) != head.uncompressed_crc:
        raise records.RecordError("CRC mismatch of the uncompressed records")
    fast = _uniform_messages(data)
    if fast is not None:
        cids, t = fast
        if len(t) and (t.min() < head.message_start_time or t.max() > head.message_end_time):
            raise records.RecordError("message log times outside the chunk's range")
        return {int(c): t[cids == c] for c in np.unique(cids)}
    times: dict[int, list[int]] = {}
    pos = 0
    while pos < len(data):
        op, n = records.read_prefix(data, pos)
        end = pos + records.RECORD_PREFIX + n
        if end > len(data) or op not in records.KNOWN_OPCODES:
            raise records.RecordError(f"bad record at chunk offset {pos}")
        if op == records.OP_MESSAGE:
            cid, _seq, t = np.frombuffer(data, np.dtype("<u2,<u4,<u8"), count=1, offset=pos + 9)[0].tolist()
            if not head.message_start_time <= t <= head.message_end_time:
                raise records.RecordError(f"message log time {t} outside the chunk's range")
            times.setdefault(cid, []).append(t)
        pos = end
    return {k: np.asarray(v, dtype=np.uint64) for k, v in times.items()}


def _uniform_messages(data: bytes) -> tuple[np.ndarray, np.ndarray] | None:
    """(channel ids, log times) when the chunk is a run of equal-length message records, else None."""
    if len(data) < records.RECORD_PREFIX + records.MESSAGE_FIXED or data[0] != records.OP_MESSAGE:
        return None
    size = records.RECORD_PREFIX + records.read_prefix(data, 0)[1]
    if len(data) % size:
        return None
    dt = np.dtype({"names": ["op", "len", "cid", "t"], "formats": ["u1", "<u8", "<u2", "<u8"],
                   "offsets": [0, 1, 9, 15], "itemsize": size})
    rec = np.frombuffer(data, dtype=dt)
    if not ((rec["op"] == records.OP_MESSAGE).all() and (rec["len"] == size - records.RECORD_PREFIX).all()):
        return None
    return rec["cid"].copy(), rec["t"].copy()
