"""The project's frame codec for devices without a public wire protocol.

The Tekscan bridge and the sensing can speak one framing design (documented
byte by byte in ``docs/framings.md``), parametrised by a :class:`FrameFormat`:

========  ====  ==========================================================
offset    size  field
========  ====  ==========================================================
0         2     sync word (per device)
2         1     kind: ``D`` data, ``R`` reply, ``E`` error reply
3         2     payload length ``L``, uint16 little-endian
5         2     sequence number, uint16 little-endian (data frames)
7         2     element count, uint16 little-endian (only if the format has it)
H         L     payload
H+L       2     CRC-16/CCITT-FALSE of bytes 2 .. H+L-1, big-endian
========  ====  ==========================================================

Commands travel the other way as ASCII lines (``START\\n``); every command is
answered by one ``R`` or ``E`` frame whose payload starts with the command's
verb. :class:`FrameDecoder` turns bytes into :class:`Packet` objects
incrementally, resynchronising after garbage; :class:`FramedPort` is the
driver side of a link, :class:`CommandReader` the device side.
"""

from __future__ import annotations

import binascii
import struct
from dataclasses import dataclass, field
from urllib.parse import quote, unquote

KIND_DATA = 0x44  # "D"
KIND_REPLY = 0x52  # "R"
KIND_ERROR = 0x45  # "E"
KINDS = frozenset((KIND_DATA, KIND_REPLY, KIND_ERROR))
CRC_INIT = 0xFFFF
MAX_LINE = 128
READ_CHUNK = 65536
QUIET_S = 0.1  # a link quiet this long while a frame is incomplete: that frame is dead


def crc16(data: bytes | bytearray | memoryview) -> int:
    """CRC-16/CCITT-FALSE (poly 0x1021, init 0xFFFF, no reflection, no final xor).

    ``binascii.crc_hqx`` computes exactly this in C; ``crc16(b"123456789") == 0x29B1``.
    """
    return binascii.crc_hqx(data, CRC_INIT)


@dataclass(frozen=True)
class FrameFormat:
    """One device's parameters of the shared framing.

    ``data_length`` is the fixed payload size of a data frame; ``None`` means
    it equals the element count (one byte per element, the Tekscan case).
    """

    name: str
    sync: bytes
    has_count: bool
    data_length: int | None = None
    max_payload: int = 1024
    _header: struct.Struct = field(init=False, repr=False, compare=False)

    def __post_init__(self) -> None:
        if len(self.sync) != 2:
            raise ValueError("the sync word is two bytes")
        object.__setattr__(self, "_header", struct.Struct("<BHHH" if self.has_count else "<BHH"))

    @property
    def header_size(self) -> int:
        """Bytes before the payload (sync word included)."""
        return 2 + self._header.size

    def overhead(self) -> int:
        """Bytes a frame adds around its payload."""
        return self.header_size + 2

    def valid_header(self, kind: int, length: int, count: int) -> bool:
        """Whether a header can start a frame (checked before waiting for the rest)."""
        if kind not in KINDS or length > self.max_payload:
            return False
        if kind != KIND_DATA:
            return True
        expected = count if self.data_length is None else self.data_length
        return length == expected and (not self.has_count or count > 0)

    def encode(self, kind: int, seq: int, payload: bytes, count: int = 0) -> bytes:
        """One frame around ``payload``."""
        fields = (kind, len(payload), seq & 0xFFFF, count) if self.has_count else (kind, len(payload), seq & 0xFFFF)
        body = self._header.pack(*fields) + bytes(payload)
        return self.sync + body + crc16(body).to_bytes(2, "big")

    def encode_data(self, seq: int, payload: bytes, count: int | None = None) -> bytes:
        return self.encode(KIND_DATA, seq, payload, len(payload) if count is None else count)

    def encode_reply(self, verb: str, text: str = "") -> bytes:
        return self.encode(KIND_REPLY, 0, _reply_text(verb, text))

    def encode_error(self, verb: str, message: str) -> bytes:
        return self.encode(KIND_ERROR, 0, _reply_text(verb or "?", message))


def _reply_text(verb: str, text: str) -> bytes:
    return (f"{verb} {text}" if text else verb).encode("ascii", "replace")


@dataclass(slots=True)
class Packet:
    """One decoded frame."""

    kind: int
    seq: int
    count: int
    payload: bytes

    @property
    def text(self) -> str:
        return self.payload.decode("ascii", "replace")


class FrameDecoder:
    """Incremental decoder: bytes in, packets out. Never raises on bad bytes.

    It looks for the sync word with ``bytes.find``, checks the header, waits
    for the whole frame, and verifies the CRC. Anything else is skipped one
    byte at a time until the next sync word; each stretch of skipped bytes
    between two good frames counts as one error (a corrupt frame or garbage).
    """

    def __init__(self, fmt: FrameFormat) -> None:
        self.fmt = fmt
        self._buf = bytearray()
        self._synced = True
        self.errors = 0
        self.skipped_bytes = 0
        self.frames = 0
        self.last_error = ""

    def reset(self) -> None:
        """Forget buffered bytes (counters are kept)."""
        self._buf.clear()
        self._synced = True

    def feed(self, data: bytes) -> list[Packet]:
        """Add received bytes; return the frames they complete, in order."""
        buf = self._buf
        buf += data
        out: list[Packet] = []
        fmt, sync, head = self.fmt, self.fmt.sync, self.fmt._header
        hsize = fmt.header_size
        pos, end = 0, len(buf)
        while True:
            i = buf.find(sync, pos)
            if i < 0:
                keep = end - 1 if end > pos and buf[end - 1] == sync[0] else end
                self._skip(keep - pos, "bytes without a sync word")
                pos = keep
                break
            if i > pos:
                self._skip(i - pos, "bytes before a sync word")
            pos = i
            if end - i < hsize:
                break
            fields = head.unpack_from(buf, i + 2)
            kind, length = fields[0], fields[1]
            count = fields[3] if fmt.has_count else 0
            if not fmt.valid_header(kind, length, count):
                self._skip(1, f"bad header (kind {kind:#04x}, length {length}, count {count})")
                pos = i + 1
                continue
            stop = i + hsize + length
            if end - stop < 2:
                break
            if crc16(buf[i + 2 : stop]) != int.from_bytes(buf[stop : stop + 2], "big"):
                self._skip(1, "checksum mismatch")
                pos = i + 1
                continue
            out.append(Packet(kind, fields[2], count, bytes(buf[i + hsize : stop])))
            self._synced = True
            pos = stop + 2
        del buf[:pos]
        self.frames += len(out)
        return out

    @property
    def pending(self) -> int:
        """Bytes held back, waiting for the rest of a frame."""
        return len(self._buf)

    def abandon(self) -> list[Packet]:
        """Give up on a frame that never completed (the link went quiet).

        Its first byte is skipped and what follows decoded: a reply that
        arrived behind a truncated frame is not held hostage by it.
        """
        if not self._buf:
            return []
        self._skip(1, "frame never completed")
        del self._buf[:1]
        return self.feed(b"")

    def _skip(self, n: int, why: str) -> None:
        if n <= 0:
            return
        self.skipped_bytes += n
        if self._synced:
            self._synced = False
            self.errors += 1
            self.last_error = f"{self.fmt.name}: lost sync: {why}"


def split_command(line: str) -> tuple[str, list[str]]:
    """``"RATE 500"`` -> ``("RATE", ["500"])``; the verb is upper-cased."""
    parts = line.split()
    return (parts[0].upper(), parts[1:]) if parts else ("", [])


def format_fields(fields: dict[str, object]) -> str:
    """``key=value`` pairs separated by spaces, values percent-quoted."""
    return " ".join(f"{k}={quote(str(v), safe='/:._-,+')}" for k, v in fields.items())


def parse_fields(text: str) -> dict[str, str]:
    """Inverse of :func:`format_fields`; words without ``=`` are ignored."""
    out = {}
    for word in text.split():
        key, eq, value = word.partition("=")
        if eq:
            out[key] = unquote(value)
    return out


class SeqUnwrapper:
    """Turns a wrapping ``bits``-bit device counter into a growing sequence number.

    :meth:`restart` marks a point where the device counter starts again at 0
    (a ``START``): numbering then continues after the last value given.
    """

    def __init__(self, bits: int = 16) -> None:
        self.mod = 1 << bits
        self._value = -1
        self._base = 0
        self._last: int | None = None

    def restart(self) -> None:
        self._base = self._value + 1
        self._last = None

    @property
    def started(self) -> bool:
        """Whether a value has been taken since the last :meth:`restart`."""
        return self._last is not None

    def peek(self, raw: int) -> tuple[int, int]:
        """What :meth:`__call__` would make of ``raw`` without taking it: the sequence number
        counted from the last :meth:`restart`, and the step from the last value (0 at the first)."""
        if self._last is None:
            return raw, 0
        step = (raw - self._last) % self.mod
        return self._value + step - self._base, step

    def __call__(self, raw: int) -> int:
        if self._last is None:
            self._value = self._base + raw
        else:
            self._value += (raw - self._last) % self.mod
        self._last = raw
        return self._value


