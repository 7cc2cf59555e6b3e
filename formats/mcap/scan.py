"""Structural scan of an MCAP file: every top-level record, located and parsed.

The scan walks the file record by record without decompressing chunks (a
chunk is skipped by its length), so it is fast even for large files. Damage
is described, not raised: a record that does not parse or a run of garbage
becomes a :class:`Damage` and the scan resynchronises at the next record it
can verify; a file that stops inside a record (a crash) ends the scan with a
``truncated`` damage. Reader and validator decide what to do with them.
"""

from __future__ import annotations

import json
from dataclasses import dataclass, field

import numpy as np

from formats.crc import crc32

from . import records
from .seq import META_SEQ_BASE

_RESYNC_OPS = np.array(
    [records.OP_SCHEMA, records.OP_CHANNEL, records.OP_CHUNK, records.OP_MESSAGE_INDEX, records.OP_METADATA, records.OP_DATA_END], dtype=np.uint8
)
_RESYNC_WINDOW = 1 << 20


@dataclass
class Damage:
    offset: int
    message: str
    truncated: bool = False
    end: int | None = None  # where the scan went on (None: it stopped)


@dataclass
class ChunkEntry:
    offset: int
    length: int  # whole record, prefix included
    head: records.ChunkHead
    index: dict[int, np.ndarray] = field(default_factory=dict)  # channel -> message index entries
    seq_base: "MetadataEntry | None" = None  # a handle.seq_base record right before the chunk


@dataclass
class MetadataEntry:
    offset: int
    name: str
    data: dict[str, str]
    end: int = 0

    def json(self) -> dict:
        """The JSON object of a handle.* record (``ValueError`` when it is not one)."""
        return json.loads(self.data["json"])


@dataclass
class Scan:
    """What the file holds, in file order."""

    size: int
    profile: str = ""
    library: str = ""
    schemas: dict[int, records.Schema] = field(default_factory=dict)
    channels: dict[int, records.Channel] = field(default_factory=dict)
    chunks: list[ChunkEntry] = field(default_factory=list)
    metadata: list[MetadataEntry] = field(default_factory=list)
    loose_messages: int = 0
    data_end: int | None = None  # offset of the Data End record
    data_crc: int | None = None
    statistics: records.Statistics | None = None
    chunk_indexes: list[records.ChunkIndex] = field(default_factory=list)
    metadata_indexes: list[tuple[int, int, str]] = field(default_factory=list)
    summary_offsets: list[tuple[int, int, int]] = field(default_factory=list)
    footer: tuple[int, int, int] | None = None
    footer_offset: int | None = None
    damage: list[Damage] = field(default_factory=list)

    @property
    def truncated(self) -> Damage | None:
        return next((d for d in self.damage if d.truncated), None)


def complete_tail(buf, size: int) -> bool:
    """True when the file ends with a Footer record and the closing magic."""
    if size < 2 * len(records.MAGIC) + records.FOOTER_RECORD_LEN:
        return False
    if bytes(buf[size - 8 : size]) != records.MAGIC:
        return False
    op, n = records.read_prefix(buf, size - 8 - records.FOOTER_RECORD_LEN)
    return op == records.OP_FOOTER and n == 20


def scan(buf, size: int) -> Scan:
    """Scan ``buf`` (bytes-like of ``size`` bytes, e.g. an mmap) from the leading magic on."""
    sc = Scan(size)
    head = bytes(buf[: min(size, 8)])
    if size < len(records.MAGIC) and records.MAGIC.startswith(head):
        sc.damage.append(Damage(size, f"file ends {size} bytes into the MCAP magic", truncated=True))
        return sc
    if head != records.MAGIC:
        sc.damage.append(Damage(0, f"does not start with the MCAP magic (starts with {head!r})"))
        return sc
    complete = complete_tail(buf, size)
    limit = size - 8 if complete else size
    pos = 8
    last_chunk: ChunkEntry | None = None
    while pos < limit:
        if limit - pos < records.RECORD_PREFIX:
            sc.damage.append(Damage(pos, f"file ends {limit - pos} bytes into a record prefix", truncated=True))
            break
        op, n = records.read_prefix(buf, pos)
        end = pos + records.RECORD_PREFIX + n
        if end > limit and not complete and _plausible_partial(buf, pos, op, n, limit):
            what = _describe_partial(buf, pos, op, limit)
            sc.damage.append(Damage(pos, f"file ends inside {what}", truncated=True))
            break
        try:
            if op not in records.KNOWN_OPCODES:
                raise records.RecordError(f"unknown opcode 0x{op:02x}")
            if end > limit:
                raise records.RecordError(f"record length {n} runs past the end of the data")
            if not _next_prefix_ok(buf, end, limit, complete) and not _exact(buf, pos, op, n, end):
                # a garbage length; a record that checks out exactly is kept and the damage starts after it
                raise records.RecordError(f"record length {n} does not lead to another record")
            last_chunk = _take(sc, buf, pos, op, end, last_chunk)
        except records.RecordError as exc:
            nxt = _resync(sc, buf, pos + 1, limit)
            sc.damage.append(Damage(pos, f"bad record: {exc}", end=nxt))
            if nxt is None:
                break
            pos = nxt
            continue
        pos = end
        if op == records.OP_FOOTER:
            if not complete:
                sc.damage.append(Damage(pos, "file ends without the closing MCAP magic", truncated=True))
            break
    return sc


def _take(sc: Scan, buf, pos: int, op: int, end: int, last_chunk: ChunkEntry | None) -> ChunkEntry | None:
    """Parse one record into ``sc``; returns the chunk that message indexes belong to."""
    start = pos + records.RECORD_PREFIX
    body = memoryview(buf)[start:end] if op != records.OP_CHUNK else None
    if op == records.OP_CHUNK:
        head = records.parse_chunk_head(buf, start, end)
        if head.compression not in records.COMPRESSIONS:
            raise records.RecordError(f"unknown chunk compression {head.compression!r}")
        entry = ChunkEntry(pos, end - pos, head)
        if sc.metadata and sc.metadata[-1].end == pos and sc.metadata[-1].name == META_SEQ_BASE:
            entry.seq_base = sc.metadata[-1]
        sc.chunks.append(entry)
        return entry
    if op == records.OP_MESSAGE_INDEX:
        ch, entries = records.parse_message_index(body)
        if last_chunk is not None:
            last_chunk.index[ch] = entries
        return last_chunk
    if op == records.OP_HEADER:
        c = records.Cursor(body)
        sc.profile, sc.library = c.string(), c.string()
    elif op == records.OP_SCHEMA:
        s = records.parse_schema(body)
        sc.schemas.setdefault(s.id, s)
    elif op == records.OP_CHANNEL:
        chan = records.parse_channel(body)
        sc.channels.setdefault(chan.id, chan)
    elif op == records.OP_METADATA:
        name, data = records.parse_metadata(body)
        sc.metadata.append(MetadataEntry(pos, name, data, end))
    elif op == records.OP_MESSAGE:
        sc.loose_messages += 1
    elif op == records.OP_DATA_END:
        sc.data_end, sc.data_crc = pos, records.Cursor(body).u32()
    elif op == records.OP_STATISTICS:
        sc.statistics = records.parse_statistics(body)
    elif op == records.OP_CHUNK_INDEX:
        sc.chunk_indexes.append(records.parse_chunk_index(body))
    elif op == records.OP_METADATA_INDEX:
        sc.metadata_indexes.append(records.parse_metadata_index(body))
    elif op == records.OP_SUMMARY_OFFSET:
        sc.summary_offsets.append(records.parse_summary_offset(body))
    elif op == records.OP_FOOTER:
        sc.footer, sc.footer_offset = records.parse_footer(body), pos
    return None


_MAX_SMALL_RECORD = 16 << 20  # only chunks (and attachments) get bigger


def _next_prefix_ok(buf, end: int, limit: int, complete: bool) -> bool:
    """Does a record (or the end of the data) follow at ``end``? Catches garbage lengths."""
    if end == limit:
        return True
    if limit - end < records.RECORD_PREFIX:
        return not complete
    op, n = records.read_prefix(buf, end)
    if op not in records.KNOWN_OPCODES:
        return False
    return end + records.RECORD_PREFIX + n <= limit or (not complete and _plausible_partial(buf, end, op, n, limit))


def _plausible_partial(buf, pos: int, op: int, n: int, limit: int) -> bool:
    """Could a record cut by the end of the file start at ``pos`` (rather than garbage)?"""
    if op not in records.KNOWN_OPCODES:
        return False
    if op != records.OP_CHUNK:
        return n <= _MAX_SMALL_RECORD
    head_end = pos + records.RECORD_PREFIX + 28
    if limit < head_end + 4:
        return True  # too little left to tell
    clen = int.from_bytes(bytes(buf[head_end : head_end + 4]), "little")
    if limit < head_end + 4 + clen:
        return clen <= 16
    return bytes(buf[head_end + 4 : head_end + 4 + clen]).decode(errors="replace") in records.COMPRESSIONS


def _describe_partial(buf, pos: int, op: int, limit: int) -> str:
    have = limit - pos
    if op == records.OP_CHUNK and have >= records.RECORD_PREFIX + 24:
        t0, t1 = np.frombuffer(bytes(buf[pos + 9 : pos + 25]), "<u8").tolist()
        return f"a chunk record at byte {pos} ({have} bytes present; it held messages of t_ns {t0}..{t1})"
    return f"a record (opcode 0x{op:02x}) at byte {pos} ({have} bytes present)"


def _plausible(buf, pos: int, limit: int) -> bool:
    """Does a record that verifies start at ``pos``, followed by another record prefix or the end?"""
    if limit - pos < records.RECORD_PREFIX:
        return False
    op, n = records.read_prefix(buf, pos)
    end = pos + records.RECORD_PREFIX + n
    if op not in records.KNOWN_OPCODES or end > limit:
        return False
    if not _exact(buf, pos, op, n, end):
        return False
    if end == limit:
        return True
    if limit - end < records.RECORD_PREFIX:
        return False
    op2, n2 = records.read_prefix(buf, end)
    return op2 in records.KNOWN_OPCODES and end + records.RECORD_PREFIX + n2 <= limit


def _exact(buf, pos: int, op: int, n: int, end: int) -> bool:
    """Strict check of a resync candidate: it parses and its fields fill the body exactly.

    (Normal parsing tolerates trailing bytes, which the MCAP spec reserves for new fields;
    a candidate found in garbage must fit exactly to be believed.)
    """
    start = pos + records.RECORD_PREFIX
    try:
        if op == records.OP_CHUNK:
            head = records.parse_chunk_head(buf, start, end)
            return head.compression in records.COMPRESSIONS and head.message_start_time <= head.message_end_time
        if op == records.OP_DATA_END:
            return n == 4
        body = memoryview(buf)[start:end]
        c = records.Cursor(body)
        if op == records.OP_MESSAGE_INDEX:
            c.u16()
            c.bytes32()
        elif op == records.OP_METADATA:
            c.string()
            c.str_map()
        elif op == records.OP_SCHEMA:
            c.u16(), c.string(), c.string(), c.bytes32()
        elif op == records.OP_CHANNEL:
            c.u16(), c.u16(), c.string(), c.string(), c.str_map()
        else:
            return False
        return c.pos == n
    except records.RecordError:
        return False


def _resync(sc: Scan, buf, start: int, limit: int) -> int | None:
    """The next offset >= ``start`` where a verifiable record begins (None: none left)."""
    pos = start
    while pos < limit:
        stop = min(limit, pos + _RESYNC_WINDOW)
        window = np.frombuffer(buf, np.uint8, count=stop - pos, offset=pos)
        for k in np.flatnonzero(np.isin(window, _RESYNC_OPS)).tolist():
            if _plausible(buf, pos + k, limit):
                return pos + k
        pos = stop
    return None


def crc_problems(buf, sc: "Scan") -> list[str]:
    """Mismatches of the data section CRC (Data End) and the summary CRC (Footer), where written."""
    out = []
    if sc.data_end is not None and sc.data_crc:
        crc = data_crc(buf, sc.data_end)
        if crc != sc.data_crc:
            out.append(f"data section CRC mismatch (stored {sc.data_crc:08x}, computed {crc:08x})")
    if sc.footer is not None and sc.footer_offset is not None:
        summary_start, _, crc = sc.footer
        if summary_start and crc:
            if summary_start > sc.footer_offset:
                return out + [f"footer summary_start {summary_start} is past the footer"]
            got = crc32(memoryview(buf)[summary_start : sc.footer_offset + records.RECORD_PREFIX + 16])
            if got != crc:
                out.append(f"summary CRC mismatch (stored {crc:08x}, computed {got:08x})")
    return out


def data_crc(buf, end: int) -> int:
    """CRC32 of the file from the start up to ``end`` (the Data End record)."""
    crc = 0
    step = 1 << 24
    for off in range(0, end, step):
        crc = crc32(memoryview(buf)[off : min(end, off + step)], crc)
    return crc
