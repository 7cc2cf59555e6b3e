"""The CyberGlove II binary serial protocol (115200 8N1): constants, error codes, rate counters, timestamps and the record parser.

The driver (:mod:`acq_clients.devices.cyberglove`) and the simulator
(:mod:`replay.sim_cyberglove`) both speak it from here.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from .delimited import Delimited

BAUDRATE = 115200
CTRL_C = b"\x03"
CLOCK_HZ = 115200  # the T command's counters count this clock
MAX_RATE_HZ = 150.0
TIMESTAMP_BYTES = 5
HEADERS = b"GS"
SENSOR_MAX = 254  # sensor bytes are 1..254 (0 ends a record; 255 is no value the glove sends)
STATUS_BITS = 0x07  # the status byte's bits: 0 always set (never NUL), 1 button, 2 light
ERRORS: dict[bytes, str] = {
    b"?": "unknown command (e?)",
    b"n": "number out of range (en)",
    b"y": "sync too fast (ey)",
    b"g": "glove not plugged in (eg)",
    b"s": "sampling too fast for the sensor count (es)",
}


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
    refused: dict[str, int] = field(default_factory=dict)  # records of this call counted in ``rejected``, by reason

    def __len__(self) -> int:
        return len(self.sensors)


class GloveParser:
    """Incremental decoder of glove data records (``G``/``S`` ... NUL).

    Records are split on NUL (sensor bytes are never 0). A piece of the right
    length that starts with a header is a record; a longer piece whose tail is
    a whole record (a truncated record or garbage before it) yields that
    record and counts one error; anything else is one broken record. A record
    whose bytes the glove cannot send (:meth:`check`: a sensor byte of 255, a
    timestamp byte without its high bit, a status bit the glove has not) is
    no record: it is counted in ``rejected`` by reason, not returned.
    """

    def __init__(self, n_sensors: int, *, status: bool = False, timestamp: bool = False) -> None:
        self.n_sensors = n_sensors
        self.status = status
        self.timestamp = timestamp
        self.record_len = 1 + n_sensors + (TIMESTAMP_BYTES if timestamp else 0) + (1 if status else 0)
        self.errors = 0
        self.rejected: dict[str, int] = {}
        self._pieces = Delimited(b"\x00", 4 * self.record_len)  # no NUL for far longer: garbage

    def reset(self) -> None:
        self._pieces.reset()

    def feed(self, data: bytes) -> GloveRecords:
        pieces, overflow = self._pieces.feed(data)
        self.errors += overflow
        good: list[bytes] = []
        glove_errors: list[bytes] = []
        refused: dict[str, int] = {}
        n = self.record_len
        for piece in pieces:
            if len(piece) == n and piece[0] in HEADERS:
                self._take(piece, good, refused)
            elif len(piece) == 3 and self._is_error(piece):
                glove_errors.append(piece[-1:])
            elif len(piece) > n and piece[-n] in HEADERS:  # a cut record ran into this one
                self._take(piece[-n:], good, refused)
                self.errors += 1
            elif self._is_error(piece):
                glove_errors.append(piece[-1:])
            else:
                self.errors += 1
        return self._records(good, glove_errors, refused)

    def _take(self, record: bytes, good: list[bytes], refused: dict[str, int]) -> None:
        why = self.check(record)
        if why is None:
            good.append(record)
        else:
            self.rejected[why] = self.rejected.get(why, 0) + 1
            refused[why] = refused.get(why, 0) + 1

    def check(self, record: bytes) -> str | None:
        """Why a record of the right length and header is none the glove sends (None: it may be)."""
        pos = 1 + self.n_sensors
        if max(record[1:pos]) > SENSOR_MAX:
            return "value_range"
        if self.timestamp:
            if min(record[pos : pos + TIMESTAMP_BYTES]) < 0x80:
                return "timestamp"
            pos += TIMESTAMP_BYTES
        if self.status and record[pos] & ~STATUS_BITS & 0xFF:
            return "status"
        return None

    def _is_error(self, piece: bytes) -> bool:
        if len(piece) not in (3, self.record_len + 2) or piece[0] not in HEADERS:
            return False
        return piece[-2:-1] == b"e"

    def _records(self, good: list[bytes], glove_errors: list[bytes], refused: dict[str, int]) -> GloveRecords:
        k = len(good)
        raw = np.frombuffer(b"".join(good), dtype=np.uint8).reshape(k, self.record_len)
        sensors = raw[:, 1 : 1 + self.n_sensors]
        pos = 1 + self.n_sensors
        stamps = np.zeros(k, dtype=np.int64)
        if self.timestamp:
            stamps = decode_timestamps(raw[:, pos : pos + TIMESTAMP_BYTES])
            pos += TIMESTAMP_BYTES
        status = raw[:, pos].copy() if self.status else np.zeros(k, dtype=np.uint8)
        return GloveRecords(sensors, status, stamps, glove_errors, refused)


def encode_timestamp(ticks: int) -> bytes:
    """A glove timestamp as 5 bytes of 7 bits each, high bit set (so never NUL)."""
    return bytes(0x80 | ((ticks >> (7 * (4 - i))) & 0x7F) for i in range(TIMESTAMP_BYTES))


def decode_timestamps(raw: np.ndarray) -> np.ndarray:
    """Inverse of :func:`encode_timestamp` for a (n, 5) byte block."""
    weights = np.array([1 << (7 * (4 - i)) for i in range(TIMESTAMP_BYTES)], dtype=np.int64)
    return ((raw.astype(np.int64) & 0x7F) * weights).sum(axis=1)


def reply_error(buf: bytes, echo: bytes) -> bytes | None:
    """The error code if ``buf`` is an error reply: ``e <code> NUL``, maybe after the echo."""
    for start in (0, len(echo)) if buf.startswith(echo) else (0,):
        if len(buf) >= start + 3 and buf[start] == 0x65 and buf[start + 2] == 0:
            return buf[start + 1 : start + 2]
    return None


def identity_text(serial: str = "SIM-0001", firmware: str = "2.0", model: str = "CyberGlove II (simulated)") -> str:
    """The glove's answer to ``?i`` (model, firmware, serial number; CR-separated lines).

    The driver records it whole as the unit's identity: another serial number
    after a reconnect is another glove.
    """
    return f"{model}\rFirmware {firmware} handle-acq\rSerial {serial}\r"
