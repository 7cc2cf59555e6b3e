"""Polhemus Liberty driver (ASCII ``F0`` and binary ``F1`` output, single and continuous).

One device frame holds one record per active station. The driver turns each
device frame into one ``polhemus/pose`` frame (position in cm, quaternion w
first, NaN rows for stations not in the frame) and one ``polhemus/counters``
frame (device timestamp ms and frame count per station).

The parsers (:class:`BinaryParser`, :class:`AsciiParser`) are pure bytes ->
records decoders; replies and framing are documented in docs/devices.md.
"""

from __future__ import annotations

import time
from typing import Any, Sequence

import numpy as np

from acq_common.errors import (
    DeviceDisconnected,
    DeviceOpenError,
    DeviceReplyError,
    DeviceTimeout,
    LibertyConfigError,
)
from acq_wire.polhemus import (
    BAUDRATE,
    CTRL_U,
    CTRL_V,
    DEFAULT_OUTPUT,
    INCH_CM,
    NO_ERROR,
    TRACKER_RATE_HZ,
    AsciiParser,
    BinaryParser,
    Reply,
    StationRecords,
    concat_records,
    implausible,
    normalise_output,
    take_records,
)
from formats.catalog import POLHEMUS_MAX_STATIONS
from formats.frames import Frame

from .base import DeviceState
from .devclock import COUNTER_SLACK_NS
from .ports import open_serial
from .serial_device import SerialDevice


class Liberty(SerialDevice):
    """Polhemus Liberty over a serial port (``port`` is a pyserial URL).

    Options: ``binary`` (``F1``, default) or ASCII; ``mode`` ``"continuous"``
    (``C``, default) or ``"single"`` (``P`` at ``rate_hz``); ``output`` the
    output list (default position, quaternion, timestamp, frame count);
    ``units`` ``"cm"`` (``U1``, default) or ``"in"`` (converted to cm);
    ``hemisphere`` (x, y, z) sent as ``H*,x,y,z``; ``stations`` the stations
    to activate (default: leave as the tracker has them). In continuous
    mode ``rate_hz`` is the tracker's update rate (default 240 Hz), used to
    back-date frames that were read together. ``silence_timeout``: no bytes
    for that long while streaming means the tracker is gone.
    """

    device = "polhemus"
    identity_keys = ("identity", "active_stations")  # ^V: model, firmware, serial; the station map

    def __init__(
        self,
        *,
        port: str = "",
        binary: bool = True,
        mode: str = "continuous",
        output: Sequence[int] = DEFAULT_OUTPUT,
        units: str = "cm",
        hemisphere: Sequence[float] | None = None,
        stations: Sequence[int] | None = None,
        reply_timeout: float = 1.0,
        silence_timeout: float = 2.0,
        **kwargs: Any,
    ) -> None:
        if mode not in ("continuous", "single"):
            raise LibertyConfigError(f"polhemus: mode must be 'continuous' or 'single', not {mode!r}")
        if units not in ("cm", "in"):
            raise LibertyConfigError(f"polhemus: units must be 'cm' or 'in', not {units!r}")
        if hemisphere is not None and len(hemisphere) != 3:
            raise LibertyConfigError(f"polhemus: hemisphere must be (x, y, z), not {hemisphere!r}")
        if stations is not None and not set(stations) <= set(range(1, POLHEMUS_MAX_STATIONS + 1)):
            raise LibertyConfigError(f"polhemus: stations must be among 1..{POLHEMUS_MAX_STATIONS}, not {stations!r}")
        items = normalise_output(output)
        super().__init__(
            port=port, binary=binary, mode=mode, output=list(items), units=units,
            hemisphere=list(hemisphere) if hemisphere is not None else None,
            stations=list(stations) if stations is not None else None, silence_timeout=silence_timeout, **kwargs,
        )
        self.binary = binary
        self.mode = mode
        self.items = items
        # with the frame count (item 9) streaming, seq is the tracker's own counter
        self.seq_source = "device" if 9 in items and mode == "continuous" else "driver"
        self.units = units
        self.hemisphere = hemisphere
        self.want_stations = stations
        self.reply_timeout = reply_timeout
        self.active: tuple[int, ...] = ()
        self.device_errors = 0
        self._wire_binary = False
        self.parser: BinaryParser | AsciiParser = self._make_parser()
        self._pending: StationRecords | None = None  # records of a frame not yet complete
        self._count = 0
        self._fc0: int | None = None
        self._last_fc: int | None = None

    def _make_parser(self) -> BinaryParser | AsciiParser:
        return BinaryParser(self.items) if self.binary else AsciiParser(self.items)

    # -- link -----------------------------------------------------------------
    def _await_reply(self, command: bytes) -> list[Reply]:
        """Read replies until the one to ``command``; raise for any error reply on the way."""
        parser = BinaryParser(self.items) if self._wire_binary else AsciiParser(self.items)
        deadline = time.monotonic() + self.reply_timeout
        got: list[Reply] = []
        while time.monotonic() < deadline:
            got += parser.feed(self._read_some()).replies
            for r in got:
                if r.is_error:
                    raise DeviceReplyError(f"polhemus: command refused: {r.text}")
            if any(r.command == command[0] for r in got):
                return got
        raise DeviceTimeout(f"polhemus: no reply to {command!r} within {self.reply_timeout} s")

    # -- Device -----------------------------------------------------------------
    def _open(self) -> None:
        self._ser = open_serial(self.port_url, baudrate=BAUDRATE, timeout=0.02, device="polhemus")
        try:
            self._write(b"P")  # leaves continuous mode if the tracker was left in it
            self._drain()
            self._ser.reset_input_buffer()
            self._configure()
        except Exception:
            self._close()
            raise

    def _configure(self) -> None:
        cmds = [b"F0\r", b"U1\r" if self.units == "cm" else b"U0\r"]
        if self.hemisphere is not None:
            x, y, z = (float(v) for v in self.hemisphere)
            cmds.append(f"H*,{x:g},{y:g},{z:g}\r".encode())
        cmds.append(("O*," + ",".join(str(i) for i in self.items) + "\r").encode())
        if self.want_stations is not None:
            for s in range(1, POLHEMUS_MAX_STATIONS + 1):
                cmds.append(CTRL_U + f"{s},{int(s in self.want_stations)}\r".encode())
        for c in cmds:
            self._write(c)
        self._wire_binary = False
        self._write(CTRL_U + b"0\r")
        self._write(CTRL_V + b"\r")
        replies = self._await_reply(CTRL_V)
        active = [r for r in replies if r.command == CTRL_U[0]]
        if not active:
            raise DeviceReplyError("polhemus: no answer to the active-station query (Ctrl-U)")
        mask = int(active[-1].text, 16)
        self.active = tuple(s for s in range(1, POLHEMUS_MAX_STATIONS + 1) if mask >> (s - 1) & 1)
        if not self.active:
            raise DeviceOpenError("polhemus: no active stations (is a sensor plugged in?)")
        who = next(r for r in replies if r.command == CTRL_V[0]).text
        if self.binary:
            self._write(b"F1\r")
            self._wire_binary = True
        self.parser = self._make_parser()
        self.info = {
            "model": who.splitlines()[0] if who else "Polhemus Liberty",
            "identity": who,
            "active_stations": ",".join(map(str, self.active)),
            "output_list": ",".join(map(str, self.items)),
            "format": "binary" if self.binary else "ascii",
            "units": "cm" + (" (converted from inches)" if self.units == "in" else ""),
        }

    def _start(self) -> None:
        self.parser.reset()
        self._pending = None
        if self.state != DeviceState.LOST:  # after a reconnect the counter goes on
            self._count = 0
            self._discard_input()  # frames sent after the last stop's drain are no part of this stream
        self._fc0 = self._last_fc = None  # the first frame count since the start, and the last kept
        self._heard()
        if self.mode == "continuous":
            self.gate.start(self._period_ns(), self.clock_scale)
            self._write(b"C\r")
        else:
            self._next_poll = time.monotonic()

    def _stop(self) -> None:
        if self._ser is not None and self.mode == "continuous":
            self._write(b"P")
            self._drain()
        self.parser.reset()

    def _read_frames(self, timeout: float) -> list[Frame]:
        if self._ser is None:
            raise DeviceDisconnected("polhemus: port is closed")
        deadline = time.monotonic() + timeout
        if self.mode == "single":
            if not self._poll_due(timeout, b"P", 60.0):
                return []
            deadline = time.monotonic() + max(timeout, self.reply_timeout)
        return self._read_stream(deadline)

    # -- frames -------------------------------------------------------------------
    def _decode(self, data: bytes, read_ns: int) -> list[Frame]:
        before = self.parser.errors
        new = self.parser.feed(data)
        self.stats.parse_errors += self.parser.errors - before
        for r in new.replies:
            if r.is_error:
                self.device_errors += 1
                self.stats.last_error = f"polhemus: {r.text}"
        self.device_errors += int(np.count_nonzero(new.error != NO_ERROR))
        if self.units == "in":
            new.position = new.position * INCH_CM
        new = self._plausible(new)
        rec = concat_records(self._pending, new) if self._pending is not None else new
        groups, rest = self._group(rec.station.tolist(), rec.frame.tolist())
        self._pending = take_records(rec, rest) if rest else None
        groups = self._in_sequence(rec, groups)
        frames = self._frames(rec, groups, read_ns) if groups else []
        counters = [f.seq for f in frames[::2]]  # the frame count: the tracker's own clock
        for k, t in enumerate(self.device_stamps(counters, read_ns, self._period_ns())):
            frames[2 * k].t_ns = frames[2 * k + 1].t_ns = t
        return frames

    def _plausible(self, new: StationRecords) -> StationRecords:
        """The station records the tracker can have sent (:func:`acq_wire.polhemus.implausible`);
        the others are rejected by reason."""
        whys = implausible(new, self.active)
        if not any(whys):
            return new
        for why in sorted(set(whys) - {""}):
            self.reject(why, whys.count(why), "a station record the tracker cannot send")
        return take_records(new, [k for k, w in enumerate(whys) if not w])

    def _in_sequence(self, rec: StationRecords, groups: list[list[int]]) -> list[list[int]]:
        """The device frames the tracker can have sent while streaming: with a frame count, each
        after the last one kept (a repeat, or one from before, is rejected: ``counter``) and none
        further on since the stream's first than its clock can have counted; without one, as many
        as its clock allows since the start (the newest kept; ``too_early``)."""
        if self.mode != "continuous" or not groups:
            return groups
        counts = rec.frame[[g[-1] for g in groups]].tolist()
        if counts[0] < 0:
            keep = self.gate.admit(len(groups))
            if keep < len(groups):
                self.reject("too_early", len(groups) - keep, "more frames than the tracker's clock allows")
            return groups[len(groups) - keep :]
        near, far, out = self.gate.bound(slack_ns=COUNTER_SLACK_NS), self.gate.bound(), []
        for g, fc in zip(groups, counts):
            step = 1 if self._last_fc is None else (fc - self._last_fc) % (1 << 32)
            bound = near if step <= 1 else far  # frames said lost must fit the clock itself
            if step == 0 or step >= 1 << 31 or (self._fc0 is not None and (fc - self._fc0) % (1 << 32) >= bound):
                self.reject("counter", 1, f"frame count {fc} out of sequence")
                continue
            self._fc0 = fc if self._fc0 is None else self._fc0
            self._last_fc = fc
            out.append(g)
        return out

    def _group(self, station: list[int], frame: list[int]) -> tuple[list[list[int]], list[int]]:
        """Station records (indexes) of each complete device frame, and those of an incomplete last one.

        A frame ends after the last active station, and before a station it
        already has or a record with another frame count (a frame cut short).
        """
        last = self.active[-1] if self.active else POLHEMUS_MAX_STATIONS
        groups: list[list[int]] = []
        cur: list[int] = []
        seen: set[int] = set()
        cur_fc = -1
        for k, (st, fc) in enumerate(zip(station, frame)):
            if cur and (st in seen or (fc >= 0 and fc != cur_fc)):
                groups.append(cur)
                cur, seen = [], set()
            if st <= POLHEMUS_MAX_STATIONS:
                cur.append(k)
                seen.add(st)
                cur_fc = fc
            if st >= last and cur:
                groups.append(cur)
                cur, seen = [], set()
        return groups, cur

    def _frames(self, rec: StationRecords, groups: list[list[int]], t_ns: int) -> list[Frame]:
        """Pose and counter frames (stations not in a frame: NaN pose, zero counters), a block at a time."""
        n = len(groups)
        rows = np.fromiter((k for g in groups for k in g), dtype=np.intp)
        which = np.repeat(np.arange(n), [len(g) for g in groups])
        slot = rec.station[rows] - 1
        pose = np.full((n, POLHEMUS_MAX_STATIONS, 7), np.nan, dtype=np.float32)
        pose[which, slot, :3] = rec.position[rows]
        pose[which, slot, 3:] = rec.quaternion[rows]
        counters = np.zeros((n, POLHEMUS_MAX_STATIONS, 2), dtype=np.uint32)
        counters[which, slot, 0] = rec.timestamp[rows]
        counters[which, slot, 1] = np.maximum(rec.frame[rows], 0)
        frame_fc = rec.frame[[g[-1] for g in groups]].tolist()
        out: list[Frame] = []
        for i, fc in enumerate(frame_fc):
            seq = fc if fc >= 0 and self.mode == "continuous" else self._count
            self._count += 1
            # one device frame, two streams: count a lost frame once (on pose)
            out += [self.frame("polhemus/pose", t_ns, seq, pose[i], t_ns),
                    Frame("polhemus/counters", t_ns, seq, counters[i], t_ns)]
        return out

    def _period_ns(self) -> int:
        """The tracker's update period while streaming (one frame count; 0 when polled: no clock to map)."""
        return int(1e9 / (self.rate_hz or TRACKER_RATE_HZ)) if self.mode == "continuous" else 0


