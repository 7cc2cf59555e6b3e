"""A Polhemus Liberty on a serial link: ASCII and binary output, single and continuous modes.

Understands ``P``, ``C``, ``F0/F1``, ``U0/U1``, ``O*,items``, ``H*,x,y,z``,
``Q0``, Ctrl-U (query ``^U0``, set ``^Us,state``), Ctrl-V and Ctrl-Y; anything
else gets an error reply. Poses come from the source's ``polhemus/pose``
stream (cm, quaternion w first), flipped into the configured hemisphere and
converted to inches under ``U0`` (the tracker's default, as on the device).
"""

from __future__ import annotations

import threading
import time
from collections.abc import Callable
from typing import Any, Sequence

import numpy as np

from acq_common.transports import SERIAL
from acq_synthetic.signals import SignalSource
from acq_wire.link import SerialLink
from acq_wire.polhemus import (
    CTRL_U,
    CTRL_V,
    CTRL_Y,
    HEADER,
    INCH_CM,
    ITEMS,
    NO_ERROR,
    SYNC,
    identity_text,
    quat_to_euler,
    record_dtype,
)
from acq_wire.streaming import SerialSimulator
from formats.catalog import POLHEMUS_MAX_STATIONS

DEFAULT_LIST = (2, 4, 1)
ERROR_CHAR = ord("E")


class LibertySimulator(SerialSimulator):
    """The tracker's behaviour over a :class:`SerialLink`.

    ``stations`` are the sensors plugged in (active); ``reset_s`` is how long
    Ctrl-Y takes. ``sent_t`` holds the simulated time of each frame sent
    (with ``keep_send_times``).
    """

    device = "polhemus"
    transport = SERIAL
    has_serial_number = True  # open(serial=...) names the simulated unit
    default_rate_hz = 240.0
    garbage_alphabet = SYNC + b"\r\n"  # delimiters and headers for --garbage (replay/garbage.py)

    def lookalike_record(self, rng: np.random.Generator) -> bytes:
        """A binary record of the current layout with random contents, for ``--garbage``."""
        lay = self._layout(ord("C"))
        size = lay.template.dtype.itemsize - HEADER.size
        station = int(rng.choice(lay.stations)) if lay.stations else 1
        return HEADER.pack(SYNC, station, ord("C"), NO_ERROR, 0, size) + rng.bytes(size)

    def __init__(
        self,
        link: SerialLink,
        *,
        rate_hz: float = 240.0,
        source: Any = None,
        stations: Sequence[int] = tuple(range(1, POLHEMUS_MAX_STATIONS + 1)),
        keep_send_times: bool = False,
        schedule: Callable[[int], float | None] | None = None,
        reset_s: float = 10.0,
        serial: str = "SIM-0001",
    ) -> None:
        super().__init__(link, rate_hz=rate_hz, keep_send_times=keep_send_times, schedule=schedule)
        self.identity = identity_text(serial)
        self.source = source if source is not None else SignalSource("polhemus")
        self.plugged = tuple(sorted(int(s) for s in stations))
        self.reset_s = reset_s
        self.sent_t: list[float] = []
        self.commands: list[bytes] = []
        self._buf = b""
        self._injected = b""
        self._inject_lock = threading.Lock()
        self._frame_layout: _FrameLayout | None = None
        self._defaults()

    def _defaults(self) -> None:
        self.binary = False
        self.cm = False
        self.items: tuple[int, ...] = DEFAULT_LIST
        self.hemisphere = np.tile([1.0, 0.0, 0.0], (POLHEMUS_MAX_STATIONS, 1))
        self.active = set(self.plugged)
        self.frame_count = 0
        self._ts0 = time.monotonic()
        self._single_t0 = time.monotonic()

    def inject(self, data: bytes) -> None:
        """Send ``data`` raw just before the next streamed record (line noise, for tests)."""
        with self._inject_lock:
            self._injected += data

    # -- records ----------------------------------------------------------------
    def frame_bytes(self, t_s: float, command: int) -> bytes:
        """One device frame (a record per active station) for simulated time ``t_s``."""
        if self.keep_send_times:
            self.sent_t.append(t_s)
        lay = self._layout(command)
        pose = self.source.block("polhemus/pose", np.array([t_s]))[0].reshape(POLHEMUS_MAX_STATIONS, 7)[lay.idx]
        pos = pose[:, :3].astype(np.float64)
        pos[(pos * lay.hemisphere).sum(axis=1) < 0] *= -1.0
        pos *= lay.scale
        quat = pose[:, 3:]
        stamp_ms, frame = self._counters(t_s, lay.idx)
        values = {2: pos, 3: pos, 7: quat, 8: stamp_ms, 9: frame, 10: lay.zeros, 11: lay.zeros}
        if lay.euler:  # only when asked for: they cost the most
            values[4] = values[5] = quat_to_euler(quat)
        self.frame_count += 1
        if not self.binary:
            return self._ascii(lay.stations, values)
        out = lay.template.copy()
        for i in lay.filled:
            out[f"i{i}"] = values[i]
        return out.tobytes()

    def _layout(self, command: int) -> "_FrameLayout":
        """What every frame of the current configuration shares (rebuilt when a setting changes)."""
        key = (command, self.binary, self.cm, self.items, tuple(sorted(self.active)), self.hemisphere.tobytes())
        if self._frame_layout is None or self._frame_layout.key != key:
            self._frame_layout = _FrameLayout(key, self.items, sorted(self.active), self.hemisphere, self.cm, command)
        return self._frame_layout

    def _counters(self, t_s: float, idx: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Device timestamp (ms) and frame count: the tracker's own, or the recorded ones on replay."""
        if "polhemus/counters" in getattr(self.source, "replayed_streams", ()):
            rec = self.source.block("polhemus/counters", np.array([t_s])).reshape(POLHEMUS_MAX_STATIONS, 2)
            return rec[idx, 0], rec[idx, 1]
        return (np.full(len(idx), int((time.monotonic() - self._ts0) * 1000) & 0xFFFFFFFF),
                np.full(len(idx), self.frame_count & 0xFFFFFFFF))

    def _ascii(self, stations: list[int], values: dict[int, np.ndarray]) -> bytes:
        lines = []
        for k, st in enumerate(stations):
            parts = [f"{st:02d} "]
            for i in self.items:
                if i == 0:
                    parts.append(" ")
                elif i == 1:
                    parts.append("\r\n")
                else:
                    fmt = ITEMS[i][2]
                    parts.append("".join(" " + fmt % v for v in np.atleast_1d(values[i][k])))
            lines.append("".join(parts))
        return "".join(lines).encode("ascii")

    def record_seq(self, k: int) -> int:
        """The counter the last record carried (its true instant is noted under it)."""
        return self.frame_count - 1

    def next_record(self, t_s: float) -> bytes:
        with self._inject_lock:
            junk, self._injected = self._injected, b""
        return junk + self.frame_bytes(t_s, ord("C"))

    # -- replies -------------------------------------------------------------------
    def _reply(self, command: int, text: str, error: int = NO_ERROR) -> None:
        body = text.encode("ascii", "replace")
        if self.binary:
            data = HEADER.pack(SYNC, 0, command, error, 0, len(body)) + body
        else:
            data = b"00" + bytes([command, error]) + b" " + body + b"\r\n"
        try:
            self.send(data)
        except OSError:
            pass

    def _error(self, cmd: bytes, message: str) -> None:
        self._reply(cmd[0] if cmd else ord("?"), f"*ERROR* {message}", ERROR_CHAR)

    # -- commands ------------------------------------------------------------------
    def on_bytes(self, data: bytes) -> None:
        self._buf += data
        while self._buf:
            if self._buf[:1] == b"P":
                self.commands.append(b"P")
                self._buf = self._buf[1:]
                self._single()
                continue
            end = self._buf.find(b"\r")
            if end < 0:
                if len(self._buf) > 256:
                    self._error(self._buf, "command too long")
                    self._buf = b""
                return
            cmd, self._buf = self._buf[:end], self._buf[end + 1 :]
            self.commands.append(cmd)
            if cmd:
                self._command(cmd)

    def _single(self) -> None:
        if self.streaming:
            self.stop_streaming()  # P ends continuous output
            return
        try:
            self.send(self.frame_bytes(time.monotonic() - self._single_t0, ord("P")))
        except OSError:
            return
        self.note_sent(1)
        if self.keep_send_times:
            self.sent_ns.append(time.time_ns())

    def _command(self, cmd: bytes) -> None:
        c, arg = cmd[:1], cmd[1:].decode("ascii", "replace").strip()
        handler = {
            b"C": self._continuous, b"F": self._format, b"U": self._units, b"O": self._output,
            b"H": self._hemi, b"Q": self._q, CTRL_U: self._stations, CTRL_V: self._who, CTRL_Y: self._reset,
        }.get(c)
        if handler is None:
            self._error(cmd, f"invalid command {cmd[:8]!r}")
            return
        try:
            handler(arg)
        except (ValueError, IndexError):
            self._error(cmd, f"invalid parameter in {cmd[:32]!r}")

    def _continuous(self, arg: str) -> None:
        if arg:
            raise ValueError(arg)
        if not self.streaming:
            self.start_streaming()

    def _format(self, arg: str) -> None:
        if arg not in ("0", "1"):
            raise ValueError(arg)
        self.binary = arg == "1"

    def _units(self, arg: str) -> None:
        if arg not in ("0", "1"):
            raise ValueError(arg)
        self.cm = arg == "1"

    def _targets(self, which: str) -> list[int]:
        if which == "*":
            return list(range(POLHEMUS_MAX_STATIONS))
        st = int(which)
        if not 1 <= st <= POLHEMUS_MAX_STATIONS:
            raise ValueError(which)
        return [st - 1]

    def _output(self, arg: str) -> None:
        which, *items = arg.split(",")
        self._targets(which)
        parsed = tuple(int(i) for i in items)
        if not parsed or any(i not in ITEMS for i in parsed) or len(set(parsed)) != len(parsed):
            raise ValueError(arg)
        self.items = parsed  # one list for all stations

    def _hemi(self, arg: str) -> None:
        which, *vec = arg.split(",")
        v = np.array([float(x) for x in vec])
        if v.shape != (3,) or not np.any(v):
            raise ValueError(arg)
        self.hemisphere[self._targets(which)] = v

    def _q(self, arg: str) -> None:
        if arg != "0":
            raise ValueError(arg)
        self._ts0 = time.monotonic()

    def _stations(self, arg: str) -> None:
        if arg in ("", "0", "*"):
            mask = sum(1 << (s - 1) for s in self.active)
            self._reply(CTRL_U[0], f"{mask:08X}")
            return
        st, state = (int(x) for x in arg.split(","))
        if not 1 <= st <= POLHEMUS_MAX_STATIONS or state not in (0, 1):
            raise ValueError(arg)
        if state and st not in self.plugged:
            self._error(CTRL_U, f"no sensor on station {st}")
            return
        (self.active.add if state else self.active.discard)(st)

    def _who(self, arg: str) -> None:
        self._reply(CTRL_V[0], self.identity)

    def _reset(self, arg: str) -> None:
        self.stop_streaming()
        time.sleep(self.reset_s)  # the tracker answers nothing while it restarts
        self._defaults()


class _FrameLayout:
    """The active stations, unit scale and hemispheres of one configuration, and for binary
    output a template frame: every station's header and the constant items already in place."""

    def __init__(self, key: tuple, items: tuple[int, ...], stations: list[int], hemisphere: np.ndarray, cm: bool,
                 command: int) -> None:
        self.key = key
        self.stations = stations
        self.idx = np.array(stations, dtype=int) - 1
        self.hemisphere = hemisphere[self.idx].copy()
        self.scale = 1.0 if cm else 1.0 / INCH_CM
        self.euler = 4 in items or 5 in items
        self.zeros = np.zeros(len(stations))
        record = record_dtype(items)
        self.template = np.zeros(len(stations), dtype=[("header", f"V{HEADER.size}"), *record.descr])
        self.template["header"] = [HEADER.pack(SYNC, st, command, NO_ERROR, 0, record.itemsize) for st in stations]
        self.filled = [i for i in items if i not in (0, 1, 10, 11)]  # 10, 11 stay zero
        if 0 in items:
            self.template["i0"] = b" "
        if 1 in items:
            self.template["i1"] = b"\r\n"
