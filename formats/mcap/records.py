"""MCAP record encoding and decoding (the subset of the MCAP v0 spec this project writes and reads).

Every record is ``opcode:u8 length:u64 body``; integers little endian;
strings ``u32 length + UTF-8``; maps ``u32 byte length + entries``.
"""

from __future__ import annotations

import struct
from dataclasses import dataclass, field

import numpy as np

from acq_common.errors import RecordError

MAGIC = b"\x89MCAP0\r\n"

OP_HEADER = 0x01
OP_FOOTER = 0x02
OP_SCHEMA = 0x03
OP_CHANNEL = 0x04
OP_MESSAGE = 0x05
OP_CHUNK = 0x06
OP_MESSAGE_INDEX = 0x07
OP_CHUNK_INDEX = 0x08
OP_ATTACHMENT = 0x09
OP_ATTACHMENT_INDEX = 0x0A
OP_STATISTICS = 0x0B
OP_METADATA = 0x0C
OP_METADATA_INDEX = 0x0D
OP_SUMMARY_OFFSET = 0x0E
OP_DATA_END = 0x0F
KNOWN_OPCODES = frozenset(range(0x01, 0x10))

RECORD_PREFIX = 9  # opcode + u64 length
MESSAGE_FIXED = 2 + 4 + 8 + 8  # channel_id, sequence, log_time, publish_time
FOOTER_RECORD_LEN = RECORD_PREFIX + 8 + 8 + 4
COMPRESSIONS = ("", "zstd", "lz4")

_U16 = struct.Struct("<H")
_U32 = struct.Struct("<I")
_U64 = struct.Struct("<Q")
_PREFIX = struct.Struct("<BQ")
_CHUNK_HEAD = struct.Struct("<QQQI")


# -- encoding -----------------------------------------------------------------
def string(text: str) -> bytes:
    raw = text.encode()
    return _U32.pack(len(raw)) + raw


def prefixed(data: bytes) -> bytes:
    return _U32.pack(len(data)) + data


def str_map(d: dict[str, str]) -> bytes:
    body = b"".join(string(k) + string(v) for k, v in sorted(d.items()))
    return prefixed(body)


def record(opcode: int, body: bytes) -> bytes:
    return _PREFIX.pack(opcode, len(body)) + body


def header_record(profile: str, library: str) -> bytes:
    return record(OP_HEADER, string(profile) + string(library))


def schema_record(schema_id: int, name: str, encoding: str, data: bytes) -> bytes:
    return record(OP_SCHEMA, _U16.pack(schema_id) + string(name) + string(encoding) + prefixed(data))


def channel_record(channel_id: int, schema_id: int, topic: str, encoding: str, metadata: dict[str, str]) -> bytes:
    body = _U16.pack(channel_id) + _U16.pack(schema_id) + string(topic) + string(encoding) + str_map(metadata)
    return record(OP_CHANNEL, body)


def message_record(channel_id: int, sequence: int, log_time: int, publish_time: int, data: bytes) -> bytes:
    body = _U16.pack(channel_id) + _U32.pack(sequence & 0xFFFFFFFF) + _U64.pack(log_time) + _U64.pack(publish_time)
    return record(OP_MESSAGE, body + data)


def metadata_record(name: str, metadata: dict[str, str]) -> bytes:
    return record(OP_METADATA, string(name) + str_map(metadata))


def chunk_record(start: int, end: int, uncompressed_size: int, crc: int, compression: str, data: bytes) -> bytes:
    body_head = _CHUNK_HEAD.pack(start, end, uncompressed_size, crc) + string(compression) + _U64.pack(len(data))
    return _PREFIX.pack(OP_CHUNK, len(body_head) + len(data)) + body_head + data


MESSAGE_INDEX_ENTRY = np.dtype([("log_time", "<u8"), ("offset", "<u8")])


def message_index_record(channel_id: int, entries: np.ndarray) -> bytes:
    """``entries`` is an array of :data:`MESSAGE_INDEX_ENTRY`."""
    raw = np.ascontiguousarray(entries, dtype=MESSAGE_INDEX_ENTRY).tobytes()
    return record(OP_MESSAGE_INDEX, _U16.pack(channel_id) + prefixed(raw))


def chunk_index_record(ci: "ChunkIndex") -> bytes:
    offsets = b"".join(_U16.pack(k) + _U64.pack(v) for k, v in sorted(ci.message_index_offsets.items()))
    body = (
        struct.pack("<QQQQ", ci.message_start_time, ci.message_end_time, ci.chunk_start_offset, ci.chunk_length)
        + prefixed(offsets)
        + _U64.pack(ci.message_index_length)
        + string(ci.compression)
        + struct.pack("<QQ", ci.compressed_size, ci.uncompressed_size)
    )
    return record(OP_CHUNK_INDEX, body)


def statistics_record(st: "Statistics") -> bytes:
    counts = b"".join(_U16.pack(k) + _U64.pack(v) for k, v in sorted(st.channel_message_counts.items()))
    body = struct.pack(
        "<QHIIIIQQ",
        st.message_count, st.schema_count, st.channel_count, st.attachment_count,
        st.metadata_count, st.chunk_count, st.message_start_time, st.message_end_time,
    ) + prefixed(counts)
    return record(OP_STATISTICS, body)


def metadata_index_record(offset: int, length: int, name: str) -> bytes:
    return record(OP_METADATA_INDEX, struct.pack("<QQ", offset, length) + string(name))


def summary_offset_record(group_opcode: int, start: int, length: int) -> bytes:
    return record(OP_SUMMARY_OFFSET, struct.pack("<BQQ", group_opcode, start, length))


def data_end_record(crc: int) -> bytes:
    return record(OP_DATA_END, _U32.pack(crc))


def footer_body_head(summary_start: int, summary_offset_start: int) -> bytes:
    """Footer record up to (not including) its CRC field: the part the summary CRC covers."""
    return _PREFIX.pack(OP_FOOTER, 20) + struct.pack("<QQ", summary_start, summary_offset_start)


# -- decoding -----------------------------------------------------------------
class Cursor:
    """Sequential little-endian reads over a record body, with bounds checks."""

    __slots__ = ("buf", "pos", "end")

    def __init__(self, buf, pos: int = 0, end: int | None = None) -> None:
        self.buf = buf
        self.pos = pos
        self.end = len(buf) if end is None else end

    def take(self, n: int) -> memoryview:
        if n < 0 or self.pos + n > self.end:
            raise RecordError(f"field of {n} bytes runs past the record end")
        out = memoryview(self.buf)[self.pos : self.pos + n]
        self.pos += n
        return out

    def unpack(self, st: struct.Struct) -> tuple:
        if self.pos + st.size > self.end:
            raise RecordError("record too short")
        out = st.unpack_from(self.buf, self.pos)
        self.pos += st.size
        return out

    def u8(self) -> int:
        return self.unpack(struct.Struct("<B"))[0]

    def u16(self) -> int:
        return self.unpack(_U16)[0]

    def u32(self) -> int:
        return self.unpack(_U32)[0]

    def u64(self) -> int:
        return self.unpack(_U64)[0]

    def string(self) -> str:
        raw = self.take(self.u32())
        try:
            return bytes(raw).decode()
        except UnicodeDecodeError as exc:
            raise RecordError(f"string is not UTF-8: {exc}") from exc

    def bytes32(self) -> memoryview:
        return self.take(self.u32())

    def str_map(self) -> dict[str, str]:
        n = self.u32()
        end = self.pos + n
        if end > self.end:
            raise RecordError("map runs past the record end")
        sub = Cursor(self.buf, self.pos, end)
        out = {}
        while sub.pos < end:
            k = sub.string()
            out[k] = sub.string()
        self.pos = end
        return out

    def int_map(self) -> dict[int, int]:
        n = self.u32()
        if n % 10:
            raise RecordError(f"u16->u64 map of {n} bytes")
        raw = self.take(n)
        return {k: v for k, v in struct.iter_unpack("<HQ", raw)} if n else {}


@dataclass
class Schema:
    id: int
    name: str
    encoding: str
    data: bytes


@dataclass
class Channel:
    id: int
    schema_id: int
    topic: str
    message_encoding: str
    metadata: dict[str, str]


@dataclass
class ChunkHead:
    """A chunk record's fields; ``records`` is (start, end) of the compressed records in the file."""

    message_start_time: int
    message_end_time: int
    uncompressed_size: int
    uncompressed_crc: int
    compression: str
    records: tuple[int, int]


@dataclass
class ChunkIndex:
    message_start_time: int
    message_end_time: int
    chunk_start_offset: int
    chunk_length: int
    message_index_offsets: dict[int, int]
    message_index_length: int
    compression: str
    compressed_size: int
    uncompressed_size: int


@dataclass
class Statistics:
    message_count: int = 0
    schema_count: int = 0
    channel_count: int = 0
    attachment_count: int = 0
    metadata_count: int = 0
    chunk_count: int = 0
    message_start_time: int = 0
    message_end_time: int = 0
    channel_message_counts: dict[int, int] = field(default_factory=dict)


def parse_schema(body) -> Schema:
    c = Cursor(body)
    return Schema(c.u16(), c.string(), c.string(), bytes(c.bytes32()))


def parse_channel(body) -> Channel:
    c = Cursor(body)
    return Channel(c.u16(), c.u16(), c.string(), c.string(), c.str_map())


def parse_metadata(body) -> tuple[str, dict[str, str]]:
    c = Cursor(body)
    return c.string(), c.str_map()


def parse_chunk_head(buf, start: int, end: int) -> ChunkHead:
    """Parse the chunk record whose body is ``buf[start:end]``."""
    c = Cursor(buf, start, end)
    t0, t1, usize, crc = c.unpack(_CHUNK_HEAD)
    comp = c.string()
    n = c.u64()
    if c.pos + n != end:
        raise RecordError(f"chunk records length {n} does not match the record length")
    return ChunkHead(t0, t1, usize, crc, comp, (c.pos, end))


def parse_message_index(body) -> tuple[int, np.ndarray]:
    c = Cursor(body)
    ch = c.u16()
    raw = c.bytes32()
    if len(raw) % MESSAGE_INDEX_ENTRY.itemsize:
        raise RecordError("message index entries are not 16-byte pairs")
    return ch, np.frombuffer(raw, dtype=MESSAGE_INDEX_ENTRY).copy()


def parse_chunk_index(body) -> ChunkIndex:
    c = Cursor(body)
    t0, t1, off, length = c.unpack(struct.Struct("<QQQQ"))
    offsets = c.int_map()
    mil = c.u64()
    comp = c.string()
    csize, usize = c.unpack(struct.Struct("<QQ"))
    return ChunkIndex(t0, t1, off, length, offsets, mil, comp, csize, usize)


def parse_statistics(body) -> Statistics:
    c = Cursor(body)
    stats = Statistics(*c.unpack(struct.Struct("<QHIIIIQQ")))
    stats.channel_message_counts = c.int_map()
    return stats


def parse_metadata_index(body) -> tuple[int, int, str]:
    c = Cursor(body)
    off, length = c.unpack(struct.Struct("<QQ"))
    return off, length, c.string()


def parse_summary_offset(body) -> tuple[int, int, int]:
    return Cursor(body).unpack(struct.Struct("<BQQ"))


def parse_footer(body) -> tuple[int, int, int]:
    return Cursor(body).unpack(struct.Struct("<QQI"))


def read_prefix(buf, pos: int) -> tuple[int, int]:
    """(opcode, body length) of the record at ``pos``."""
    return _PREFIX.unpack_from(buf, pos)
