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
import select
import struct
import time
from dataclasses import dataclass, field
from typing import Any, ClassVar
from urllib.parse import quote, unquote

from formats.catalog import DEFAULT_STREAMS, stream
from formats.frames import Frame

from .base import Device, open_serial, plain_fd, read_waiting
from .errors import DeviceDisconnected, DeviceError, DeviceOpenError, DeviceReplyError, DeviceTimeout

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


class CommandReader:
    """Device side: split incoming bytes into command lines (LF or CR ends a line).

    An over-long line comes out as ``None`` so the device can answer an error.
    """

    def __init__(self, max_line: int = MAX_LINE) -> None:
        self.max_line = max_line
        self._buf = bytearray()
        self._overflow = False

    def feed(self, data: bytes) -> list[str | None]:
        out: list[str | None] = []
        buf = self._buf
        buf += data.replace(b"\r", b"\n")
        while (i := buf.find(b"\n")) >= 0:
            line, self._buf = bytes(buf[:i]), buf[i + 1 :]
            buf = self._buf
            if self._overflow or len(line) > self.max_line:
                self._overflow = False
                out.append(None)
            elif line.strip():
                out.append(line.decode("ascii", "replace").strip())
        if len(buf) > self.max_line:
            buf.clear()
            self._overflow = True
        return out


class CommandServer:
    """Device side of the commands: every line gets one ``R`` or ``E`` frame.

    For a simulator or bridge with ``fmt``, ``send``, ``commands`` (the lines
    received) and ``_reader`` (a :class:`CommandReader`). Verb ``X`` is
    answered by a method ``_cmd_x(args) -> reply text``; a ``ValueError`` or
    ``IndexError`` it raises is answered ``bad value: ...``.
    """

    fmt: FrameFormat

    def on_bytes(self, data: bytes) -> None:
        for line in self._reader.feed(data):
            self.send(self.answer(line))

    def answer(self, line: str | None) -> bytes:
        """The reply frame to one command line (``None``: a line that was too long)."""
        if line is None:
            return self.fmt.encode_error("?", "line too long")
        self.commands.append(line)
        verb, args = split_command(line)
        handler = getattr(self, "_cmd_" + verb.lower(), None) if verb.isalpha() else None
        if handler is None:
            return self.fmt.encode_error(verb, "unknown command")
        try:
            return self.fmt.encode_reply(verb, handler(args) or "")
        except (ValueError, IndexError) as exc:
            return self.fmt.encode_error(verb, f"bad value: {exc}")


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


class FramedPort:
    """Driver side of a framed link: send commands, collect replies and data.

    ``port`` is an open pyserial port with read timeout 0; waiting is done
    with ``select`` on its descriptor, so a read returns as soon as bytes
    arrive and takes all of them (also for ``socket://``). Data packets that
    arrive while waiting for a reply are kept and handed out by the next
    :meth:`read`.
    """

    def __init__(self, port, fmt: FrameFormat, device: str, *, decoder: FrameDecoder | None = None) -> None:
        self.port = port
        self.device = device
        self.decoder = decoder or FrameDecoder(fmt)
        self._pending: list[Packet] = []
        self._got_bytes = False
        try:
            self._fd: int | None = port.fileno()
        except (AttributeError, OSError, ValueError):
            self._fd = None

    def command(self, line: str, *, timeout: float = 1.0, keep_data: bool = True) -> str:
        """Send one command; return the reply text after the verb.

        Raises DeviceReplyError for an ``E`` reply, DeviceTimeout if none comes.
        """
        if not line.isascii() or "\n" in line or "\r" in line:
            raise DeviceError(f"{self.device}: a command is one line of ASCII, not {line!r}")
        verb = split_command(line)[0]
        self._write((line + "\n").encode("ascii"))
        deadline = time.monotonic() + timeout
        reply: Packet | None = None
        quiet_since = time.monotonic()
        while reply is None and time.monotonic() < deadline:
            packets = self._receive(min(deadline - time.monotonic(), QUIET_S))
            if self._got_bytes:
                quiet_since = time.monotonic()
            elif self.decoder.pending and time.monotonic() - quiet_since >= QUIET_S:
                packets = self.decoder.abandon()  # a truncated frame must not hide the reply behind it
                quiet_since = time.monotonic()
            for p in packets:
                if p.kind == KIND_DATA:
                    if keep_data:
                        self._pending.append(p)
                elif reply is None and p.text.partition(" ")[0] == verb:
                    reply = p  # (a reply with another verb is late, for an earlier command)
        if reply is not None:
            rest = reply.text.partition(" ")[2]
            if reply.kind == KIND_ERROR:
                raise DeviceReplyError(f"{self.device}: command {line!r} refused: {rest}")
            return rest
        raise DeviceTimeout(f"{self.device}: no reply to {line!r} within {timeout:g} s")

    def read(self, timeout: float) -> list[Packet]:
        """Data packets that arrived within ``timeout`` (replies are dropped)."""
        if self._pending:
            out, self._pending = self._pending, []
            return out + [p for p in self._receive(0.0) if p.kind == KIND_DATA]
        deadline = time.monotonic() + timeout
        while True:
            out = [p for p in self._receive(deadline - time.monotonic()) if p.kind == KIND_DATA]
            if out or time.monotonic() >= deadline:
                return out

    def discard(self) -> None:
        """Drop everything received so far (e.g. after a stop)."""
        self._pending.clear()
        try:
            self.port.reset_input_buffer()
        except OSError as exc:
            raise DeviceDisconnected(f"{self.device}: port gone: {exc}") from exc
        self.decoder.reset()

    def _receive(self, timeout: float) -> list[Packet]:
        """What arrives within ``timeout`` (at least one poll), through the decoder."""
        import serial

        self._got_bytes = False
        try:
            if not self._wait(timeout):
                return []
            fd = plain_fd(self.port)
            # whatever is there (the port's timeout is 0)
            data = read_waiting(fd, READ_CHUNK) if fd is not None else self.port.read(READ_CHUNK)
        except (serial.SerialException, OSError) as exc:
            raise DeviceDisconnected(f"{self.device}: port gone: {exc}") from exc
        self._got_bytes = bool(data)
        return self.decoder.feed(data) if data else []

    def _wait(self, timeout: float) -> bool:
        if self._fd is not None:
            return bool(select.select([self._fd], [], [], max(timeout, 0.0))[0])
        deadline = time.monotonic() + timeout  # URL handlers without a descriptor (loop://): poll
        while not self.port.in_waiting:
            if time.monotonic() >= deadline:
                return False
            time.sleep(0.001)
        return True

    def _write(self, data: bytes) -> None:
        import serial

        try:
            self.port.write(data)
        except (serial.SerialException, OSError) as exc:
            raise DeviceDisconnected(f"{self.device}: port gone: {exc}") from exc

    def close(self) -> None:
        try:
            self.port.close()
        except OSError:
            pass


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

    def __call__(self, raw: int) -> int:
        if self._last is None:
            self._value = self._base + raw
        else:
            self._value += (raw - self._last) % self.mod
        self._last = raw
        return self._value


class FramedSerialDevice(Device):
    """Base of the drivers on a framed serial link (Tekscan bridge, sensing can).

    ``port`` is a pyserial URL. On open the driver stops any stream, asks
    ``ID`` (filling ``info``) and applies its configuration (:meth:`_configure`);
    subclasses turn data packets into frames in :meth:`_decode`.
    """

    fmt: ClassVar[FrameFormat]
    default_baudrate: ClassVar[int] = 115200

    def __init__(
        self, *, port: str = "", baudrate: int | None = None, reply_timeout: float = 1.0, **options: Any
    ) -> None:
        super().__init__(port=port, baudrate=baudrate or self.default_baudrate, **options)
        if self.rate_hz is None:
            self.rate_hz = stream(DEFAULT_STREAMS[self.device][0]).rate_hz
        self.port = port
        self.baudrate = baudrate or self.default_baudrate
        self.reply_timeout = reply_timeout
        self.decoder = FrameDecoder(self.fmt)
        self.bad_frames = 0  # well framed, but not a usable sample
        self.period_ns = int(1e9 / self.rate_hz)
        self._link: FramedPort | None = None
        self._seq = SeqUnwrapper()

    def command(self, line: str, *, keep_data: bool = True) -> str:
        """Send one command and return the reply text (see the device's command list)."""
        if self._link is None:
            raise DeviceError(f"{self.device}: not open")
        return self._link.command(line, timeout=self.reply_timeout, keep_data=keep_data)

    def _open(self) -> None:
        port = open_serial(self.port, baudrate=self.baudrate, timeout=0, device=self.device)
        self._link = FramedPort(port, self.fmt, self.device, decoder=self.decoder)
        self.decoder.reset()
        errors = self.decoder.errors
        try:
            self.command("STOP", keep_data=False)
            self._link.discard()
            # Bytes before the STOP reply belong to a stream someone else left running
            # (maybe cut mid-frame): not errors of this session.
            self.decoder.errors = errors
            self.info = {"port": self.port, **parse_fields(self.command("ID"))}
            self._configure()
        except DeviceTimeout as exc:
            self._close()
            raise DeviceOpenError(f"{self.device}: {self.port} does not answer like a {self.device}: {exc}") from exc
        except DeviceError:
            self._close()
            raise

    def _configure(self) -> None:
        """Apply the driver's settings after ``ID`` (default: nothing)."""

    def _start(self) -> None:
        self.command("START")
        self._seq.restart()

    def _stop(self) -> None:
        self.command("STOP", keep_data=False)
        if self._link is not None:
            self._link.discard()

    def _close(self) -> None:
        if self._link is not None:
            self._link.close()
            self._link = None

    def _read_internal(self, timeout: float) -> list[Frame]:
        if self._link is None:
            raise DeviceDisconnected(f"{self.device}: not connected")
        seen = self.decoder.errors
        packets = self._link.read(timeout)
        frames = self._decode(packets, self.stamp()) if packets else []
        if self.decoder.errors != seen:
            self.stats.last_error = self.decoder.last_error
        self.stats.parse_errors = self.decoder.errors + self.bad_frames
        return frames

    def bad_samples(self, n: int, why: str) -> None:
        """Count ``n`` well-framed packets that are not usable samples."""
        if n:
            self.bad_frames += n
            self.stats.last_error = f"{self.device}: {why}"

    def _decode(self, packets: list[Packet], now: int) -> list[Frame]:
        raise NotImplementedError
