"""A CyberGlove II on a serial link, speaking the glove's binary protocol.

Answers the binary commands (``G``, ``S``/Ctrl-C, ``?S ?N ?G ?i ?L ?W ?U ?D
?T``, ``N U D F L W M T``, Ctrl-R) and the ASCII ``t c1 c2`` rate command,
replies ``e?``/``en``/``es`` to bad commands and ``eg`` inside data records
while ``glove_connected`` is false. Sensor values come from the source
(``cyberglove/joints`` or ``cyberglove/joints18``), clipped to 1..254.
"""

from __future__ import annotations

import struct
import threading
import time
from collections.abc import Callable
from typing import Any

import numpy as np

from acq_common.transports import SERIAL
from acq_synthetic.signals import SignalSource
from acq_wire.cyberglove import (
    CLOCK_HZ,
    CTRL_C,
    HEADERS,
    MAX_RATE_HZ,
    SENSOR_MAX,
    counters_rate,
    encode_timestamp,
    identity_text,
)
from acq_wire.link import SerialLink
from acq_wire.streaming import SerialSimulator

# command byte -> number of value bytes that follow it
_ARG_LEN = {b"N": 1, b"U": 1, b"D": 1, b"F": 1, b"L": 1, b"W": 1, b"M": 3, b"T": 4}
_FLAGS = (b"U", b"D", b"F", b"L", b"W")
# Sensor bytes clipped to 1..SENSOR_MAX by a byte table (``bytes.translate``): np.clip's bytes, in one call
_CLIP = bytes(min(max(v, 1), SENSOR_MAX) for v in range(256))


class CyberGloveSimulator(SerialSimulator):
    """The glove's firmware behaviour over a :class:`SerialLink`.

    ``sensors`` (18 or 22) is the glove model; ``glove_connected`` false makes
    data commands answer ``eg``; ``restart_s`` is how long Ctrl-R takes.
    """

    device = "cyberglove"
    transport = SERIAL
    has_serial_number = True  # open(serial=...) names the simulated unit
    default_rate_hz = 100.0
    garbage_alphabet = b"\x00" + HEADERS  # delimiters and headers for --garbage (replay/garbage.py)

    def lookalike_record(self, rng: np.random.Generator) -> bytes:
        """A record of the glove's shape (its model and flags) with random contents, for ``--garbage``."""
        n = self.n_sensors + (5 if self.flags[b"D"] else 0) + (1 if self.flags[b"U"] else 0)
        return b"S" + rng.integers(1, 256, n, dtype=np.uint8).tobytes() + b"\x00"

    def __init__(
        self,
        link: SerialLink,
        *,
        rate_hz: float = 100.0,
        source: Any = None,
        sensors: int = 22,
        keep_send_times: bool = False,
        schedule: Callable[[int], float | None] | None = None,
        restart_s: float = 1.75,
        serial: str = "SIM-0001",
    ) -> None:
        super().__init__(link, rate_hz=rate_hz, keep_send_times=keep_send_times, schedule=schedule)
        if sensors not in (18, 22):
            raise ValueError(f"cyberglove simulator: sensors must be 18 or 22, not {sensors}")
        self.max_sensors = sensors
        self.n_sensors = sensors
        self.source = source if source is not None else SignalSource("cyberglove")
        self.glove_connected = True
        self.restart_s = restart_s
        self.identity = identity_text(serial)
        self.flags = {k: 0 for k in _FLAGS}
        self.flags[b"L"] = 1
        self.mask = (1 << 24) - 1
        self.counters = (round(CLOCK_HZ / rate_hz), 1)
        self.sent_t: list[float] = []  # simulated time of each record (with keep_send_times)
        self.commands: list[bytes] = []  # every command received, for inspection
        self._buf = b""
        self._injected = b""
        self._inject_lock = threading.Lock()
        self._poll_t0 = time.monotonic()

    def inject(self, data: bytes) -> None:
        """Send ``data`` raw just before the next streamed record (line noise, for tests)."""
        with self._inject_lock:
            self._injected += data

    @property
    def stream_name(self) -> str:
        return "cyberglove/joints" if self.n_sensors == 22 else "cyberglove/joints18"

    # -- records --------------------------------------------------------------
    def record(self, header: bytes, t_s: float) -> bytes:
        """One data record (``G`` or ``S``) for simulated time ``t_s``."""
        if not self.glove_connected:
            return header + b"eg\x00"
        if self.keep_send_times:
            self.sent_t.append(t_s)
        values = self.source.block(self.stream_name, np.array([t_s]))[0]
        if values.dtype == np.uint8:
            out = header + values.tobytes().translate(_CLIP)
        else:
            out = header + np.clip(values, 1, SENSOR_MAX).astype(np.uint8).tobytes()
        if self.flags[b"D"]:
            out += encode_timestamp(int(t_s * 1000.0))
        if self.flags[b"U"]:
            status = int(self.source.block("cyberglove/status", np.array([t_s]))[0, 0]) & ~0x06
            out += bytes([(status | (self.flags[b"L"] << 2) | 0x01) & 0xFF])  # bit 0 set: never NUL
        return out + b"\x00"

    def next_record(self, t_s: float) -> bytes:
        with self._inject_lock:
            junk, self._injected = self._injected, b""
        return junk + self.record(b"S", t_s)

    # -- commands ---------------------------------------------------------------
    def on_bytes(self, data: bytes) -> None:
        self._buf += data
        while self._buf:
            used = self._command(self._buf)
            if used == 0:
                return  # incomplete
            self.commands.append(self._buf[:used])
            self._buf = self._buf[used:]

    def _reply(self, data: bytes) -> None:
        try:
            self.send(data)
        except OSError:
            pass  # nobody listening

    def _command(self, buf: bytes) -> int:
        """Execute the command at the start of ``buf``; return the bytes used (0: incomplete)."""
        c = buf[:1]
        if c == CTRL_C:
            self.stop_streaming()
            return 1
        if c == b"\x12":
            self.stop_streaming()
            time.sleep(self.restart_s)  # the firmware restarting answers nothing meanwhile
            self._reply(b"\x12\x00")
            return 1
        if c == b"G":
            if self.streaming:
                return 1  # the glove ignores polls while streaming
            t = time.monotonic() - self._poll_t0
            self._reply(self.record(b"G", t))
            if self.glove_connected:
                self.note_sent(1)
                if self.keep_send_times:
                    self.sent_ns.append(time.time_ns())
            return 1
        if c == b"S":
            if not self.glove_connected:
                self._reply(b"Seg\x00")
            elif not self.streaming:
                self.start_streaming()
            return 1
        if c == b"?":
            return self._query(buf)
        if c in _ARG_LEN:
            n = _ARG_LEN[c]
            if len(buf) < 1 + n:
                return 0
            self._setting(c, buf[1 : 1 + n])
            return 1 + n
        if c == b"t":
            end = buf.find(b"\r")
            if end < 0:
                return 0 if len(buf) < 32 else self._error(b"?", len(buf))
            self._ascii_rate(buf[:end])
            return end + 1
        return self._error(b"?", 1)

    def _error(self, code: bytes, used: int) -> int:
        self._reply(b"e" + code + b"\x00")
        return used

    def _query(self, buf: bytes) -> int:
        if len(buf) < 2:
            return 0
        q = buf[1:2]
        values = {
            b"S": bytes([self.max_sensors]),
            b"N": bytes([self.n_sensors]),
            b"G": bytes([0x01 | (0x02 if self.glove_connected else 0)]),
            b"U": bytes([self.flags[b"U"]]),
            b"D": bytes([self.flags[b"D"]]),
            b"F": bytes([self.flags[b"F"]]),
            b"L": bytes([self.flags[b"L"]]),
            b"W": bytes([self.flags[b"W"]]),
            b"T": struct.pack(">HH", *self.counters),
            b"M": self.mask.to_bytes(3, "big"),
            b"i": self.identity.encode("ascii"),
        }
        if q not in values:
            return self._error(b"?", 2)
        self._reply(b"?" + q + values[q] + b"\x00")
        return 2

    def _setting(self, c: bytes, arg: bytes) -> None:
        if c == b"N":
            if arg[0] not in (18, 22) or arg[0] > self.max_sensors:
                self._error(b"n", 0)
                return
            self.n_sensors = arg[0]
        elif c in _FLAGS:
            if arg[0] > 1:
                self._error(b"n", 0)
                return
            self.flags[c] = arg[0]
        elif c == b"M":
            self.mask = int.from_bytes(arg, "big")
        elif c == b"T":
            c1, c2 = struct.unpack(">HH", arg)
            if not self._set_rate(c1, c2):
                return
        self._reply(c + arg + b"\x00")

    def _set_rate(self, c1: int, c2: int) -> bool:
        if c1 == 0 or c2 == 0:
            self._error(b"n", 0)
            return False
        rate = counters_rate(c1, c2)
        if rate > MAX_RATE_HZ * 1.001:
            self._error(b"s", 0)
            return False
        self.counters = (c1, c2)
        self.rate_hz = rate
        if self.streaming:
            self.start_streaming()  # the new period starts now
        return True

    def _ascii_rate(self, line: bytes) -> None:
        parts = line.split()
        try:
            c1, c2 = int(parts[1]), int(parts[2])
        except (IndexError, ValueError):
            self._error(b"n", 0)
            return
        if self._set_rate(c1, c2):
            self._reply(line + b"\r\x00")
