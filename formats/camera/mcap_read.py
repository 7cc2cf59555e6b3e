"""Read a camera run's MCAP file: frames with their bytes, header, events, footer.

The file is read from its start, record by record, so a file cut by a crash
gives every frame of every whole chunk; a chunk whose CRC fails is reported
(``strict``: raised) and skipped.
"""

from __future__ import annotations

import json
import mmap
import os
import struct
from collections.abc import Iterator

from acq_common.errors import CorruptRecordingError, FormatError, RecordError
from formats.crc import crc32
from formats.mcap import records
from formats.meta import ClockRecord, Event, Footer

from . import cdr
from .frames import CameraHeader, EncodedBlock, EncodedFrame, h264_key, not_samples
from .mcap_frames import LIBRARY, META_CLOCK, META_EVENT, META_FOOTER, META_HEADER

_MESSAGE_HEAD = struct.Struct("<HIQQ")  # channel id, sequence, log time, publish time


class FramesMcapReader:
    """Frames of a camera MCAP file, in file order (``frames()``); ``header``, ``events``,
    ``clock``, ``footer`` (None: cut) and ``problems`` once read."""

    def __init__(self, path: str | os.PathLike, *, strict: bool = True) -> None:
        self.path = os.fspath(path)
        self.strict = strict
        self.problems: list[str] = []
        self.events: list[Event] = []
        self.clock: list[ClockRecord] = []
        self.footer: Footer | None = None
        self.cut = False
        self._f = open(self.path, "rb")
        size = os.fstat(self._f.fileno()).st_size
        if size < len(records.MAGIC):
            raise FormatError(f"{self.path}: too short for MCAP ({size} bytes)")
        self._buf = mmap.mmap(self._f.fileno(), 0, access=mmap.ACCESS_READ)
        self._channels: dict[int, str] = {}
        self._header: CameraHeader | None = None
        self._body_start = self._read_start()

    @property
    def header(self) -> CameraHeader:
        assert self._header is not None, "load() reads the header or fails"
        return self._header

    def close(self) -> None:
        self._buf.close()
        self._f.close()

    def __enter__(self) -> FramesMcapReader:
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    def _read_start(self) -> int:
        buf = self._buf
        if buf[: len(records.MAGIC)] != records.MAGIC:
            raise FormatError(f"{self.path}: not an MCAP file")
        pos = len(records.MAGIC)
        for op, body, nxt in self._records(pos, len(buf)):
            if op == records.OP_HEADER:
                c = records.Cursor(body)
                c.string()
                if c.string() != LIBRARY:
                    raise FormatError(f"{self.path}: an MCAP file, but not a camera recording")
            elif op == records.OP_CHANNEL:
                ch = records.parse_channel(body)
                self._channels[ch.id] = ch.metadata.get("stream", ch.topic.lstrip("/"))
            elif op == records.OP_METADATA:
                name, meta = records.parse_metadata(body)
                if name == META_HEADER:
                    self._header = CameraHeader.from_dict(json.loads(meta["json"]))
                    return nxt
        raise FormatError(f"{self.path}: no camera header at the start")

    def _records(self, pos: int, end: int) -> Iterator[tuple[int, memoryview, int]]:
        """(opcode, body, next position) of each whole record in ``buf[pos:end]``."""
        buf = self._buf
        while pos < end:
            if pos + records.RECORD_PREFIX > end:
                self._cut(pos)
                return
            op, n = records.read_prefix(buf, pos)
            start = pos + records.RECORD_PREFIX
            if start + n > end:
                self._cut(pos)
                return
            yield op, memoryview(buf)[start : start + n], start + n
            pos = start + n

    def _cut(self, pos: int) -> None:
        self.cut = True
        self.problems.append(f"file cut at byte {pos} (a record runs past the end): what follows is lost")

    def frames(self) -> Iterator[EncodedFrame]:
        """Every frame in the file, in file order, with its bytes."""
        for op, body, _ in self._records(self._body_start, len(self._buf)):
            if op == records.OP_CHUNK:
                yield from self._chunk(body)
            elif op == records.OP_MESSAGE:
                yield self._message(body)
            elif op == records.OP_METADATA:
                self._meta(*records.parse_metadata(body))
            elif op == records.OP_DATA_END:
                return

    def places(self) -> Iterator[tuple[str, int, int, int, int]]:
        """``(stream, t_ns, seq, offset, length)`` of every frame's message body in the file, in
        file order, without copying a picture (what a lazy reader seeks to: chunks are stored
        uncompressed, so a message lies whole at its place); ``events``, ``clock`` and ``footer``
        are read on the way."""
        base = memoryview(self._buf)
        for op, body, nxt in self._records(self._body_start, len(self._buf)):
            start = nxt - len(body)
            if op == records.OP_MESSAGE:
                yield self._place(body, start)
            elif op == records.OP_METADATA:  # events, clock records, the footer: read as frames() reads them
                self._meta(*records.parse_metadata(body))
            elif op == records.OP_DATA_END:
                return
            elif op == records.OP_CHUNK:
                head = records.parse_chunk_head(body, 0, len(body))
                data = body[head.records[0] : head.records[1]]
                if head.compression or (head.uncompressed_crc and crc32(data) & 0xFFFFFFFF != head.uncompressed_crc):
                    self._damaged(f"chunk of {head.message_start_time}..{head.message_end_time} unreadable: skipped")
                    continue
                at = start + head.records[0]
                for rop, rec, rnxt in _inner(data):
                    if rop == records.OP_MESSAGE:
                        yield self._place(rec, at + rnxt - len(rec))
        del base

    def _place(self, body: memoryview, offset: int) -> tuple[str, int, int, int, int]:
        cid, seq, log_time = records.Cursor(body).unpack(_MESSAGE_HEAD)[:3]
        return self._channels.get(cid, f"channel{cid}"), log_time, seq, offset, len(body)

    def frame_at_place(self, offset: int, length: int) -> EncodedFrame:
        """The frame whose message body is at ``offset`` (from :meth:`places`)."""
        return self._message(memoryview(self._buf)[offset : offset + length])

    def load(self):
        """Refused with a clear error: a camera recording has frames, not the samples a Recording holds."""
        raise not_samples(self.path, "importers.load")

    def blocks(self) -> Iterator[EncodedBlock]:
        """The frames as one block per stream (what a recorder counts a file by)."""
        per: dict[str, list[EncodedFrame]] = {}
        for f in self.frames():
            per.setdefault(f.stream, []).append(f)
        for name, fs in per.items():
            yield EncodedBlock.from_frames(name, fs)

    def _meta(self, name: str, meta: dict[str, str]) -> None:
        obj = json.loads(meta["json"])
        if name == META_EVENT:
            self.events.append(Event.from_dict(obj))
        elif name == META_CLOCK:
            self.clock.append(ClockRecord.from_dict(obj))
        elif name == META_FOOTER:
            self.footer = Footer.from_dict(obj)

    def _chunk(self, body: memoryview) -> Iterator[EncodedFrame]:
        head = records.parse_chunk_head(body, 0, len(body))
        data = body[head.records[0] : head.records[1]]
        if head.compression:
            self._damaged(f"chunk compressed with {head.compression!r}; camera files store chunks uncompressed")
            return
        if head.uncompressed_crc and crc32(data) & 0xFFFFFFFF != head.uncompressed_crc:
            self._damaged(f"chunk of {head.message_start_time}..{head.message_end_time} fails its CRC: skipped")
            return
        for op, rec, _ in _inner(data):
            if op == records.OP_MESSAGE:
                yield self._message(rec)
            elif op == records.OP_CHANNEL:
                ch = records.parse_channel(rec)
                self._channels[ch.id] = ch.metadata.get("stream", ch.topic.lstrip("/"))

    def _message(self, body: memoryview) -> EncodedFrame:
        c = records.Cursor(body)
        cid, seq, log_time, publish_time = c.u16(), c.u32(), c.u64(), c.u64()
        _, _, view, fmt = cdr.decode(body[records.MESSAGE_FIXED :])
        data = bytes(view)
        key = h264_key(data) if fmt == "h264" else True
        return EncodedFrame(self._channels.get(cid, f"channel{cid}"), log_time, seq, data, fmt, publish_time, key)

    @staticmethod
    def _message_data(message: bytes | memoryview) -> memoryview:
        """The encoded picture in one message's CDR payload (as any MCAP reader gives it)."""
        return cdr.decode(message)[2]

    def _damaged(self, why: str) -> None:
        if self.strict:
            raise CorruptRecordingError(f"{self.path}: {why}")
        self.problems.append(why)


def _inner(data: memoryview) -> Iterator[tuple[int, memoryview, int]]:
    pos = 0
    while pos < len(data):
        if pos + records.RECORD_PREFIX > len(data):
            raise RecordError("chunk records cut")
        op, n = records.read_prefix(data, pos)
        start = pos + records.RECORD_PREFIX
        yield op, data[start : start + n], start + n
        pos = start + n


def validate(path: str | os.PathLike) -> list[str]:
    """Every problem of a camera MCAP file: damage, a cut end, frames that do not decode."""
    out: list[str] = []
    try:
        with FramesMcapReader(path, strict=False) as r:
            n = 0
            for f in r.frames():
                n += 1
                if f.encoding not in ("jpeg", "png", "h264"):
                    out.append(f"frame {f.seq} of {f.stream}: format {f.encoding!r}")
            out += r.problems
            if r.footer is None:
                out.append("no footer: the file was not closed (cut by a crash?)")
            elif sum(s.count for s in r.footer.streams.values()) != n:
                out.append(f"footer counts {sum(s.count for s in r.footer.streams.values())} frames, file holds {n}")
    except (FormatError, RecordError, ValueError) as exc:
        out.append(str(exc))
    return out
