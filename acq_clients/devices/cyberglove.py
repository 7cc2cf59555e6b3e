"""CyberGlove II driver (binary serial protocol, 115200 8N1).

The glove answers binary commands with an echo of the command, the value and
a NUL. Data records are ``G`` (poll reply) or ``S`` (streamed), one byte per
sensor (1..254, never 0), optionally a 5-byte timestamp (``D1``) and a status
byte (``U1``), then NUL. The sampling period is set with ``T`` and two
big-endian 16-bit counters; period = c1 * c2 / 115200 s, so ``T 1152 1`` is
100 Hz (see docs/devices.md).

:class:`GloveParser` is the pure bytes -> records decoder; :class:`CyberGlove`
is the :class:`~acq_clients.devices.base.Device`.
"""

from __future__ import annotations

import struct
import time
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from formats.frames import Frame

from .base import DeviceState, open_serial
from .errors import DeviceDisconnected, DeviceError, DeviceOpenError, DeviceReplyError, DeviceTimeout
from .serial_device import Delimited, SerialDevice

BAUDRATE = 115200
CTRL_C = b"\x03"
CLOCK_HZ = 115200  # the T command's counters count this clock
MAX_RATE_HZ = 150.0
TIMESTAMP_BYTES = 5
HEADERS = b"GS"

ERRORS: dict[bytes, str] = {
    b"?": "unknown command (e?)",
    b"n": "number out of range (en)",
    b"y": "sync too fast (ey)",
    b"g": "glove not plugged in (eg)",
    b"s": "sampling too fast for the sensor count (es)",
}


class GloveConfigError(DeviceError, ValueError):
    """Driver options the glove cannot be set to."""


def error_message(code: bytes) -> str:
    """Human-readable text of a glove error code (the byte after ``e``)."""
    return ERRORS.get(code, f"error {code!r}")


def rate_counters(rate_hz: float) -> tuple[int, int]:
    """The two ``T`` counters for ``rate_hz``: c1 * c2 = 115200 / rate (c2 as small as possible)."""
    if not rate_hz > 0:
        raise ValueError(f"rate must be positive, got {rate_hz}")
    ticks = max(1, round(CLOCK_HZ / rate_hz))
    c2 = 1
    while ticks // c2 > 0xFFFF:
        c2 += 1
    return ticks // c2, c2


def counters_rate(c1: int, c2: int) -> float:
    """The sampling rate (Hz) that ``T c1 c2`` sets."""
    return CLOCK_HZ / (c1 * c2)


@dataclass
class GloveRecords:
    """What one :meth:`GloveParser.feed` call decoded."""

    sensors: np.ndarray  # (n, n_sensors) uint8
    status: np.ndarray  # (n,) uint8 (zeros when the status byte is off)
    timestamps: np.ndarray  # (n,) int64 glove timestamps (zeros when off)
    errors: list[bytes] = field(default_factory=list)  # glove error codes seen in data records

    def __len__(self) -> int:
        return len(self.sensors)


class GloveParser:
    """Incremental decoder of glove data records (``G``/``S`` ... NUL).

    Records are split on NUL (sensor bytes are never 0). A piece of the right
    length that starts with a header is a record; a longer piece whose tail is
    a whole record (a truncated record or garbage before it) yields that
    record and counts one error; anything else is one broken record.
    """

    def __init__(self, n_sensors: int, *, status: bool = False, timestamp: bool = False) -> None:
        self.n_sensors = n_sensors
        self.status = status
        self.timestamp = timestamp
        self.record_len = 1 + n_sensors + (TIMESTAMP_BYTES if timestamp else 0) + (1 if status else 0)
        self.errors = 0
        self._pieces = Delimited(b"\x00", 4 * self.record_len)  # no NUL for far longer: garbage

    def reset(self) -> None:
        self._pieces.reset()

    def feed(self, data: bytes) -> GloveRecords:
        pieces, overflow = self._pieces.feed(data)
        self.errors += overflow
        good: list[bytes] = []
        glove_errors: list[bytes] = []
        n = self.record_len
        for piece in pieces:
            if len(piece) == n and piece[0] in HEADERS:
                good.append(piece)
            elif len(piece) == 3 and self._is_error(piece):
                glove_errors.append(piece[-1:])
            elif len(piece) > n and piece[-n] in HEADERS:  # a cut record ran into this one
                good.append(piece[-n:])
                self.errors += 1
            elif self._is_error(piece):
                glove_errors.append(piece[-1:])
            else:
                self.errors += 1
        return self._records(good, glove_errors)

    def _is_error(self, piece: bytes) -> bool:
        if len(piece) not in (3, self.record_len + 2) or piece[0] not in HEADERS:
            return False
        return piece[-2:-1] == b"e"

    def _records(self, good: list[bytes], glove_errors: list[bytes]) -> GloveRecords:
        k = len(good)
        raw = np.frombuffer(b"".join(good), dtype=np.uint8).reshape(k, self.record_len)
        sensors = raw[:, 1 : 1 + self.n_sensors]
        pos = 1 + self.n_sensors
        stamps = np.zeros(k, dtype=np.int64)
        if self.timestamp:
            stamps = decode_timestamps(raw[:, pos : pos + TIMESTAMP_BYTES])
            pos += TIMESTAMP_BYTES
        status = raw[:, pos].copy() if self.status else np.zeros(k, dtype=np.uint8)
        return GloveRecords(sensors, status, stamps, glove_errors)


def encode_timestamp(ticks: int) -> bytes:
    """A glove timestamp as 5 bytes of 7 bits each, high bit set (so never NUL)."""
    return bytes(0x80 | ((ticks >> (7 * (4 - i))) & 0x7F) for i in range(TIMESTAMP_BYTES))


def decode_timestamps(raw: np.ndarray) -> np.ndarray:
    """Inverse of :func:`encode_timestamp` for a (n, 5) byte block."""
    weights = np.array([1 << (7 * (4 - i)) for i in range(TIMESTAMP_BYTES)], dtype=np.int64)
    return ((raw.astype(np.int64) & 0x7F) * weights).sum(axis=1)


class CyberGlove(SerialDevice):
    """CyberGlove II over a serial port (``port`` is a pyserial URL).

    Options: ``mode`` ``"stream"`` (default; ``S`` ... Ctrl-C) or ``"poll"``
    (``G`` per sample at ``rate_hz``); ``rate_hz`` sets the glove's sampling
    period with ``T`` (streaming) or the poll rate; ``sensors`` sets the
    sensor count (18 or 22; default: what the glove reports); ``status``
    enables the status byte (stream ``cyberglove/status``); ``timestamp``
    enables the glove's 5-byte timestamps (``D1``; ``last_glove_time``
    holds the latest); ``reply_timeout`` bounds every command;
    ``silence_timeout``: no bytes for that long while streaming means the
    glove is gone (switched off, out of radio range). ``seq`` is
    the driver's record counter (the glove numbers nothing).
    """

    device = "cyberglove"

    def __init__(
        self,
        *,
        port: str = "",
        mode: str = "stream",
        sensors: int | None = None,
        status: bool = False,
        timestamp: bool = False,
        reply_timeout: float = 1.0,
        silence_timeout: float = 2.0,
        **kwargs: Any,
    ) -> None:
        if mode not in ("stream", "poll"):
            raise GloveConfigError(f"cyberglove: mode must be 'stream' or 'poll', not {mode!r}")
        if kwargs.get("rate_hz") is not None and not kwargs["rate_hz"] > 0:
            raise GloveConfigError(f"cyberglove: rate must be positive, not {kwargs['rate_hz']}")
        super().__init__(port=port, mode=mode, sensors=sensors, status=status, timestamp=timestamp,
                         silence_timeout=silence_timeout, **kwargs)
        self.mode = mode
        self.want_sensors = sensors
        self.want_status = status
        self.want_timestamp = timestamp
        self.reply_timeout = reply_timeout
        self.glove_errors = 0
        self.last_glove_time = 0
        self.parser = GloveParser(22)
        self._count = 0
        self._period_ns = 0  # the glove's sampling period, from ?T

    # -- commands -----------------------------------------------------------
    def command(self, cmd: bytes, value_len: int) -> bytes:
        """Send a binary command; return the value bytes of its reply (after the echo).

        Raises DeviceReplyError for an ``e`` reply, DeviceTimeout if the
        glove does not answer within ``reply_timeout``.
        """
        self._write(cmd)
        want = len(cmd) + value_len + 1
        echo = cmd[:2] if cmd.startswith(b"?") else cmd
        buf = self._read_until(lambda b: len(b) >= want or reply_error(b, echo) is not None, cmd)
        code = reply_error(buf, echo)
        if code is not None:
            raise DeviceReplyError(f"cyberglove: command {cmd!r} refused: {error_message(code)}")
        if not buf.startswith(echo) or buf[want - 1] != 0:
            raise DeviceReplyError(f"cyberglove: unexpected reply {buf!r} to {cmd!r}")
        return buf[len(echo) : want - 1]

    def query_text(self, cmd: bytes) -> str:
        """Send a query whose reply is text up to NUL (``?i``)."""
        self._write(cmd)
        buf = self._read_until(lambda b: b"\x00" in b, cmd)
        code = reply_error(buf, cmd)
        if code is not None:
            raise DeviceReplyError(f"cyberglove: command {cmd!r} refused: {error_message(code)}")
        body = buf[: buf.index(b"\x00")]
        if body.startswith(cmd):
            body = body[len(cmd) :]
        return body.decode("ascii", "replace").replace("\r", "\n").strip()

    def _read_until(self, done, cmd: bytes) -> bytes:
        deadline = time.monotonic() + self.reply_timeout
        buf = b""
        while not done(buf):
            if time.monotonic() >= deadline:
                raise DeviceTimeout(f"cyberglove: no reply to {cmd!r} within {self.reply_timeout} s (got {buf!r})")
            buf += self._read_some()
        return buf

    # -- Device -------------------------------------------------------------
    def _open(self) -> None:
        self._ser = open_serial(self.port_url, baudrate=BAUDRATE, timeout=0.02, device="cyberglove")
        try:
            self._ser.write(CTRL_C)  # in case the glove was left streaming
            self._drain()
            self._ser.reset_input_buffer()
            self._configure()
        except Exception:
            self._close()
            raise

    def _configure(self) -> None:
        max_sensors = self.command(b"?S", 1)[0]
        if self.want_sensors is not None:
            self.command(b"N" + bytes([self.want_sensors]), 0)
        n = self.command(b"?N", 1)[0]
        if n not in (18, 22):
            raise DeviceOpenError(f"cyberglove: {n} sensors reported; only 18 and 22 are supported")
        conn = self.command(b"?G", 1)[0]
        if not conn & 0x02:
            raise DeviceReplyError("cyberglove: glove not plugged in (?G reports no glove connected)")
        if not conn & 0x01:
            raise DeviceReplyError("cyberglove: glove not initialised (?G bit 0 clear)")
        self.command(b"U" + bytes([int(self.want_status)]), 0)
        self.command(b"D" + bytes([int(self.want_timestamp)]), 0)
        if self.rate_hz and self.mode == "stream":
            c1, c2 = rate_counters(self.rate_hz)
            self.command(b"T" + struct.pack(">HH", c1, c2), 0)
        c1, c2 = struct.unpack(">HH", self.command(b"?T", 4))
        glove_rate = counters_rate(c1, c2) if c1 and c2 else 0.0
        self._period_ns = int(1e9 / glove_rate) if glove_rate and self.mode == "stream" else 0
        info = self.query_text(b"?i")
        self.parser = GloveParser(n, status=self.want_status, timestamp=self.want_timestamp)
        self.streams = ["cyberglove/joints" if n == 22 else "cyberglove/joints18"]
        if self.want_status:
            self.streams.append("cyberglove/status")
        self.info = {
            "model": "CyberGlove II",
            "max_sensors": str(max_sensors),
            "sensors": str(n),
            "connection_status": f"0x{conn:02x}",
            "identity": info,
        }
        if glove_rate:
            self.info["glove_rate_hz"] = f"{glove_rate:.6g}"
        if self.rate_hz:
            self.info["rate_hz"] = f"{self.rate_hz:g}"

    def _start(self) -> None:
        self.parser.reset()
        if self.state != DeviceState.LOST:  # after a reconnect the counter goes on
            self._count = 0
        self._last_rx = time.monotonic()
        if self.mode == "stream":
            self._write(b"S")
        else:
            self._next_poll = time.monotonic()

    def _stop(self) -> None:
        if self.mode == "stream" and self._ser is not None:
            self._write(CTRL_C)
            self._drain()
        self.parser.reset()

    def _read_frames(self, timeout: float) -> list[Frame]:
        if self._ser is None:
            raise DeviceDisconnected("cyberglove: port is closed")
        if self.mode == "poll":
            return self._poll(timeout)
        deadline = time.monotonic() + timeout
        frames: list[Frame] = []
        while not frames:
            data = self._read_some()
            if data:
                frames = self._decode(data, self.stamp())
            if time.monotonic() >= deadline:
                break
        return frames

    def _poll(self, timeout: float) -> list[Frame]:
        if not self._poll_due(timeout, b"G", 100.0):
            return []
        deadline = time.monotonic() + max(timeout, self.reply_timeout)
        frames: list[Frame] = []
        while not frames and time.monotonic() < deadline:
            data = self._read_some()
            if data:
                frames = self._decode(data, self.stamp())
        return frames

    def _decode(self, data: bytes, t_ns: int) -> list[Frame]:
        before = self.parser.errors
        rec = self.parser.feed(data)
        self.stats.parse_errors += self.parser.errors - before
        if rec.errors:
            self.glove_errors += len(rec.errors)
            self.stats.last_error = "cyberglove: " + error_message(rec.errors[-1])
        if self.want_timestamp and len(rec):
            self.last_glove_time = int(rec.timestamps[-1])
        frames: list[Frame] = []
        joints, status = self.streams[0], self.want_status
        for i, t in enumerate(self.spread_stamps(len(rec), t_ns, self._period_ns)):
            seq = self._count
            self._count += 1
            frames.append(self.frame(joints, t, seq, rec.sensors[i].copy()))
            if status:
                frames.append(Frame("cyberglove/status", t, seq, rec.status[i : i + 1].copy()))
        return frames


def reply_error(buf: bytes, echo: bytes) -> bytes | None:
    """The error code if ``buf`` is an error reply: ``e <code> NUL``, maybe after the echo."""
    for start in (0, len(echo)) if buf.startswith(echo) else (0,):
        if len(buf) >= start + 3 and buf[start] == 0x65 and buf[start + 2] == 0:
            return buf[start + 1 : start + 2]
    return None
