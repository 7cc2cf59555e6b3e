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
from typing import Any

import numpy as np

from acq_common.errors import (
    DeviceDisconnected,
    DeviceOpenError,
    DeviceReplyError,
    DeviceTimeout,
    GloveConfigError,
)
from acq_wire.cyberglove import (
    BAUDRATE,
    CTRL_C,
    GloveParser,
    counters_rate,
    error_message,
    rate_counters,
    reply_error,
)
from formats.frames import Frame

from .base import DeviceState
from .glove_steps import HOLD_PERIODS, HOLD_QUIET_NS, Accepted, StepJudge, step_limit
from .ports import open_serial
from .serial_device import SerialDevice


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
    the driver's record counter (the glove numbers nothing); with
    ``timestamp`` it is the record's number from the glove's timestamps (a
    record lost on the link leaves a gap, counted as a drop).
    """

    device = "cyberglove"
    identity_keys = ("identity", "sensors")  # ?i: model, firmware and serial number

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
        self.seq_source = "device" if timestamp and mode == "stream" else "driver"  # see _numbers
        self.want_sensors = sensors
        self.want_status = status
        self.want_timestamp = timestamp
        self.reply_timeout = reply_timeout
        self.glove_errors = 0
        self.last_glove_time = 0
        self.parser = GloveParser(22)
        self._count = 0
        self._period_ns = 0  # the glove's sampling period, from ?T
        self._stamp0: tuple[int, int] | None = None
        self._steps: StepJudge | None = None  # the plain stream's judge of steps (made at the first read)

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

    def device_rates(self) -> dict[str, float]:
        """Streaming at the glove's own rate (no ``rate_hz`` given), the rate it reports is the nominal one."""
        own = float(self.info.get("glove_rate_hz", 0) or 0)
        if self.rate_hz or not own or self.mode != "stream":
            return super().device_rates()
        return {s: own for s in self.streams}

    def _start(self) -> None:
        self.parser.reset()
        if self.state != DeviceState.LOST:  # after a reconnect the counter goes on
            self._count = 0
            # Records the glove sent after the last stop's drain had ended are no part of this
            # stream: numbered as its first, their early read times would anchor its clock.
            self._discard_input()
            self._steps = None  # a new stream: no record to compare with
        self._stamp0 = None  # (first timestamp, its record number) since S
        self._last_ms: int | None = None
        self._asked = 0  # polls not answered yet
        self._heard()
        if self.mode == "stream":
            self.gate.start(self._period_ns, self.clock_scale)
            self._write(b"S")
        else:
            self._next_poll = time.monotonic()

    def _stop(self) -> None:
        # records still held for their steps are taken (no evidence against them), released as
        # the clock's warm-up holds are (release_held): the stop is no evidence either
        self._held += self._accepted(self._steps.release() if self._steps else [])
        if self.mode == "stream" and self._ser is not None:
            self._write(CTRL_C)
            self._drain()
        self.parser.reset()

    def holding(self) -> bool:
        """Also while records wait for their steps to be judged (a run's end waits for them)."""
        return super().holding() or bool(self._steps and self._steps.held)

    def _read_frames(self, timeout: float) -> list[Frame]:
        if self._ser is None:
            raise DeviceDisconnected("cyberglove: port is closed")
        if self.mode == "poll":
            return self._poll(timeout)
        frames = self._read_stream(time.monotonic() + timeout)
        if not frames and self._steps is not None:  # a quiet line: what waits for a next record
            frames = self._accepted(self._steps.expire(self.gate.clock()))
        return frames

    def _poll(self, timeout: float) -> list[Frame]:
        if not self._poll_due(timeout, b"G", 100.0):
            return []
        self._asked += 1
        deadline = time.monotonic() + max(timeout, self.reply_timeout)
        frames: list[Frame] = []
        while not frames and time.monotonic() < deadline:
            data = self._read_some()
            if data:
                frames = self._decode(data, self.clock())
        return frames

    def _numbers(self, stamps) -> list[int | None]:
        """Record numbers from the glove's millisecond timestamps: the periods since the first
        record's (a record lost leaves a gap; never fewer than one more than the last). None for a
        record the glove cannot have sent: its stamp not after the last one's, or its number
        beyond what the glove's clock can have counted since the start (``too_early``)."""
        out: list[int | None] = []
        last = self._count - 1
        for ms in stamps.tolist():
            if self._last_ms is not None and int(ms) <= self._last_ms:
                self.reject("timestamp", detail=f"stamp {int(ms)} ms not after {self._last_ms} ms")
                out.append(None)
                continue
            if self._stamp0 is None:
                self._stamp0 = (int(ms), self._count)
            ms0, k0 = self._stamp0
            k = max(k0 + round((int(ms) - ms0) * 1_000_000 / self._period_ns), last + 1)
            if k - k0 >= self.gate.bound():
                self.reject("too_early", detail=f"stamp {int(ms)} ms is ahead of the glove's clock")
                out.append(None)
                continue
            self._last_ms, last = int(ms), k
            out.append(k)
        return out

    def _admitted(self, n: int) -> int:
        """How many of ``n`` records just read the glove can have sent (the newest are kept): one
        per poll. Records with the glove's timestamps are judged each by its own
        (:meth:`_numbers`); plain streamed ones by their steps, then the clock (:meth:`_plain`)."""
        if self.mode != "poll":
            return n
        m = min(n, self._asked)
        self._asked -= m
        if m < n:
            self.reject("unasked", n - m, f"{n} records in one read where the glove can have sent {m}")
        return m

    def _plain(self, sensors: np.ndarray, status: np.ndarray, read_ns: int) -> list[Frame]:
        """A plain streamed read (no timestamps): records judged by their steps (a look-alike
        far from the hand's last record and from the next is ``implausible``), the survivors by
        the glove's clock (``too_early``), numbered on as they are accepted."""
        if self._steps is None:
            hold_ns = max(int(HOLD_PERIODS * self._period_ns / self.clock_scale), HOLD_QUIET_NS)
            self._steps = StepJudge(step_limit(self._period_ns), sensors.shape[1], hold_ns)
        rows = np.concatenate([sensors, status[:, None]], axis=1) if self.want_status else sensors
        accepted, implausible = self._steps.judge(rows, read_ns, self.gate.clock())
        self.reject("implausible", implausible, "a record no hand's step leads to or from")
        return self._accepted(accepted)

    def _accepted(self, groups: list[Accepted]) -> list[Frame]:
        """Frames of accepted records (a group per read), those the glove's clock allows."""
        frames: list[Frame] = []
        joints, n, status = self.streams[0], self.parser.n_sensors, self.want_status
        for g in groups:
            k = len(g.rows)
            m = self.gate.admit(k, g.gate_ns)
            if m < k:
                self.reject("too_early", k - m, f"{k} records where the glove can have sent {m}")
            counters = range(self._count, self._count + m)
            stamps = self.device_stamps(counters, g.read_ns, self._period_ns)
            for row, seq, t in zip(g.rows[k - m :], counters, stamps):
                frames.append(self.frame(joints, t, seq, row[:n].copy(), g.read_ns))
                if status:
                    frames.append(Frame("cyberglove/status", t, seq, row[n:].copy(), g.read_ns))
            self._count += m
        return frames

    def _decode(self, data: bytes, read_ns: int) -> list[Frame]:
        before = self.parser.errors
        rec = self.parser.feed(data)
        self.stats.parse_errors += self.parser.errors - before
        if rec.refused:
            for why in self.parser.rejected:  # in the order the parser first saw each reason
                self.reject(why, rec.refused.get(why, 0))
        if rec.errors:
            self.glove_errors += len(rec.errors)
            self.stats.last_error = "cyberglove: " + error_message(rec.errors[-1])
        if self.mode == "stream" and not self.want_timestamp:
            return self._plain(rec.sensors, rec.status, read_ns)
        keep = len(rec) - self._admitted(len(rec))
        sensors, status_bytes, stamps = rec.sensors[keep:], rec.status[keep:], rec.timestamps[keep:]
        frames: list[Frame] = []
        joints, status = self.streams[0], self.want_status
        # The glove's clock is its sample sequence at its period. Its optional timestamps count
        # whole milliseconds: too coarse to time a sample, but they number the records, so
        # one lost on the radio link leaves a gap instead of shifting every later instant.
        if self.want_timestamp and self._period_ns:
            numbered = self._numbers(stamps)
            rows = [i for i, k in enumerate(numbered) if k is not None]
            counters = [k for k in numbered if k is not None]  # those of ``rows``
        else:
            rows = list(range(len(sensors)))
            counters = list(range(self._count, self._count + len(rows)))
        if self.want_timestamp and rows:
            self.last_glove_time = int(stamps[rows[-1]])
        for i, seq, t in zip(rows, counters, self.device_stamps(counters, read_ns, self._period_ns)):
            self._count = seq + 1
            frames.append(self.frame(joints, t, seq, sensors[i].copy(), read_ns))
            if status:
                frames.append(Frame("cyberglove/status", t, seq, status_bytes[i : i + 1].copy(), read_ns))
        return frames
