"""Polhemus Liberty driver (ASCII ``F0`` and binary ``F1`` output, single and continuous).

One device frame holds one record per active station. The driver turns each
device frame into one ``polhemus/pose`` frame (position in cm, quaternion w
first, NaN rows for stations not in the frame) and one ``polhemus/counters``
frame (device timestamp ms and frame count per station).

The parsers (:class:`BinaryParser`, :class:`AsciiParser`) are pure bytes ->
records decoders; replies and framing are documented in docs/devices.md.
"""

from __future__ import annotations

import struct
import time
from dataclasses import dataclass, field
from typing import Any, Sequence

import numpy as np

from formats.catalog import POLHEMUS_MAX_STATIONS
from formats.frames import Frame

from .base import DeviceState, open_serial
from .errors import DeviceDisconnected, DeviceError, DeviceOpenError, DeviceReplyError, DeviceTimeout
from .serial_device import Delimited, SerialDevice

BAUDRATE = 115200
SYNC = b"LY"
HEADER = struct.Struct("<2sBBBBH")  # sync, station, command, error, reserved, payload size
CTRL_U, CTRL_V, CTRL_Y = b"\x15", b"\x16", b"\x19"
INCH_CM = 2.54
MAX_STATIONS_WIRE = 16  # the 240/16 model; the catalog keeps 8
NO_ERROR = 0x20
TRACKER_RATE_HZ = 240.0  # update rate of the Liberty 240/8; give rate_hz for other models

# output item -> (binary field dtype, number of values, ASCII printf format of one value)
ITEMS: dict[int, tuple[str, int, str]] = {
    0: ("S1", 1, ""),  # space
    1: ("S2", 1, ""),  # CR/LF
    2: ("<f4", 3, "%9.3f"),  # position
    3: ("<f4", 3, "%11.5f"),  # extended-precision position
    4: ("<f4", 3, "%9.3f"),  # Euler angles az, el, roll (degrees)
    5: ("<f4", 3, "%11.5f"),  # extended-precision Euler angles
    7: ("<f4", 4, "%9.5f"),  # quaternion w, x, y, z
    8: ("<u4", 1, "%d"),  # timestamp, ms
    9: ("<u4", 1, "%d"),  # frame count
    10: ("<u4", 1, "%d"),  # stylus buttons
    11: ("<u4", 1, "%d"),  # distortion level
}
DEFAULT_OUTPUT = (2, 7, 8, 9, 1)


class LibertyConfigError(DeviceError, ValueError):
    """Driver options the tracker cannot be set to."""


def normalise_output(items: Sequence[int]) -> tuple[int, ...]:
    """The output list the driver sends: unique items in order, spaces and CR/LF moved to one final CR/LF."""
    out: list[int] = []
    for i in items:
        i = int(i)
        if i not in ITEMS:
            raise LibertyConfigError(f"polhemus: output item {i} is not supported (known: {sorted(ITEMS)})")
        if i not in (0, 1) and i not in out:
            out.append(i)
    if not any(i in out for i in (2, 3)):
        raise LibertyConfigError("polhemus: the output list needs a position item (2 or 3)")
    return (*out, 1)


def record_dtype(items: Sequence[int]) -> np.dtype:
    """Binary payload layout of one station record for an output list."""
    fields = []
    for i in items:
        kind, n, _ = ITEMS[i]
        fields.append((f"i{i}", kind, (n,)) if n > 1 else (f"i{i}", kind))
    return np.dtype(fields)


def ascii_width(items: Sequence[int]) -> int:
    """Number of whitespace-separated numbers in one ASCII station line."""
    return sum(ITEMS[i][1] for i in items if i not in (0, 1))


def euler_to_quat(euler_deg: np.ndarray) -> np.ndarray:
    """Liberty Euler angles (azimuth Z, elevation Y, roll X; degrees) -> quaternions (w, x, y, z)."""
    half = np.radians(np.asarray(euler_deg, dtype=np.float64)) / 2.0
    cy, sy = np.cos(half[..., 0]), np.sin(half[..., 0])
    cp, sp = np.cos(half[..., 1]), np.sin(half[..., 1])
    cr, sr = np.cos(half[..., 2]), np.sin(half[..., 2])
    return np.stack(
        [
            cy * cp * cr + sy * sp * sr,
            cy * cp * sr - sy * sp * cr,
            cy * sp * cr + sy * cp * sr,
            sy * cp * cr - cy * sp * sr,
        ],
        axis=-1,
    )


def quat_to_euler(q: np.ndarray) -> np.ndarray:
    """Inverse of :func:`euler_to_quat` (degrees)."""
    q = np.asarray(q, dtype=np.float64)
    w, x, y, z = q[..., 0], q[..., 1], q[..., 2], q[..., 3]
    az = np.arctan2(2 * (w * z + x * y), 1 - 2 * (y * y + z * z))
    el = np.arcsin(np.clip(2 * (w * y - z * x), -1.0, 1.0))
    roll = np.arctan2(2 * (w * x + y * z), 1 - 2 * (x * x + y * y))
    return np.degrees(np.stack([az, el, roll], axis=-1))


@dataclass
class Reply:
    """A non-data answer of the tracker (station 0): query result or error."""

    command: int
    error: int
    payload: bytes

    @property
    def is_error(self) -> bool:
        return self.error != NO_ERROR

    @property
    def text(self) -> str:
        return self.payload.decode("ascii", "replace").strip()


@dataclass
class StationRecords:
    """Station records decoded by one parser call, as arrays (one row per record)."""

    station: np.ndarray  # (n,) int
    error: np.ndarray  # (n,) uint8
    position: np.ndarray  # (n, 3) float64, tracker units
    quaternion: np.ndarray  # (n, 4) float64, NaN if no orientation item
    timestamp: np.ndarray  # (n,) uint32, 0 if not in the list
    frame: np.ndarray  # (n,) int64, -1 if not in the list
    replies: list[Reply] = field(default_factory=list)

    def __len__(self) -> int:
        return len(self.station)


def _records(items: Sequence[int], station, error, cols: dict[int, np.ndarray], replies) -> StationRecords:
    n = len(station)
    pos = cols.get(2, cols.get(3))
    if 7 in cols:
        quat = cols[7].astype(np.float64)
    elif 4 in cols or 5 in cols:
        quat = euler_to_quat(cols.get(4, cols.get(5)))
    else:
        quat = np.full((n, 4), np.nan)
    return StationRecords(
        station=np.asarray(station, dtype=np.int64),
        error=np.asarray(error, dtype=np.uint8),
        position=np.asarray(pos, dtype=np.float64).reshape(n, 3),
        quaternion=quat.reshape(n, 4),
        timestamp=np.asarray(cols[8], dtype=np.uint32) if 8 in cols else np.zeros(n, np.uint32),
        frame=np.asarray(cols[9], dtype=np.int64) if 9 in cols else np.full(n, -1, np.int64),
        replies=replies,
    )


class BinaryParser:
    """Incremental decoder of binary (``F1``) records: ``LY`` header + little-endian payload.

    Resynchronises on the next ``LY`` after a bad header; a record whose end
    is not followed by another ``LY`` and that contains a plausible header
    inside was cut short: it is dropped and decoding resumes at that header.
    """

    def __init__(self, items: Sequence[int]) -> None:
        self.items = tuple(items)
        self.dtype = record_dtype(self.items)
        self.errors = 0
        self._buf = b""

    def reset(self) -> None:
        self._buf = b""

    def _plausible(self, buf: bytes, i: int) -> bool:
        if len(buf) < i + HEADER.size:
            return buf[i : i + 2] == SYNC
        _, st, _cmd, _err, _res, size = HEADER.unpack_from(buf, i)
        if st == 0:
            return size < 1024
        return st <= MAX_STATIONS_WIRE and size == self.dtype.itemsize

    def feed(self, data: bytes) -> StationRecords:
        buf = self._buf + data
        payloads: list[bytes] = []
        heads: list[tuple[int, int]] = []
        replies: list[Reply] = []
        pos = 0
        while True:
            pos += self._whole_records(buf, pos, payloads, heads)
            i = buf.find(SYNC, pos)
            if i < 0:
                keep = 1 if buf[pos:].endswith(SYNC[:1]) else 0  # maybe the start of a sync word
                if len(buf) - keep > pos:
                    self.errors += 1
                pos = len(buf) - keep
                break
            if i > pos:
                self.errors += 1  # garbage before the sync word
            if len(buf) < i + HEADER.size:
                pos = i
                break
            _, st, cmd, err, _res, size = HEADER.unpack_from(buf, i)
            if not self._plausible(buf, i):
                self.errors += 1
                pos = i + 1
                continue
            end = i + HEADER.size + size
            if end > len(buf):
                pos = i
                break
            after = buf[end : end + 2]
            if after != SYNC:
                j = self._inner_header(buf, i + 2, end + 1)
                if j is None and not after and buf[end - 1] == SYNC[0]:
                    j = end - 1  # the first half of a sync word, the rest not yet here: maybe cut short
                if j is not None:  # a header inside: cut short, or a coincidence in the payload
                    if len(after) < 2:
                        pos = i  # decide when the next bytes show whether a record follows
                        break
                    self.errors += 1
                    pos = j
                    continue
            body = buf[i + HEADER.size : end]
            if st == 0:
                replies.append(Reply(cmd, err, body))
            else:
                payloads.append(body)
                heads.append((st, err))
            pos = end
        self._buf = buf[pos:]
        if len(self._buf) > 1 << 16:
            self.errors += 1
            self._buf = b""
        return self._decode(payloads, heads, replies)

    def _whole_records(self, buf: bytes, pos: int, payloads: list[bytes], heads: list[tuple[int, int]]) -> int:
        """Bytes of the station records at ``pos`` decoded at once, without a loop per record.

        Takes the records that are well formed and followed by another such
        record (so neither cut short nor followed by garbage); everything else
        is left to the record-by-record decoding.
        """
        size = HEADER.size + self.dtype.itemsize
        n = (len(buf) - pos) // size
        if n < 2:
            return 0
        rows = np.frombuffer(buf, dtype=np.uint8, count=n * size, offset=pos).reshape(n, size)
        station = rows[:, 2]
        ok = ((rows[:, 0] == SYNC[0]) & (rows[:, 1] == SYNC[1]) & (station >= 1) & (station <= MAX_STATIONS_WIRE)
              & ((rows[:, 6].astype(np.int64) | rows[:, 7].astype(np.int64) << 8) == self.dtype.itemsize))
        good = n if ok.all() else int(np.argmin(ok))
        take = good - 1  # the last good one is judged by what follows it
        if take < 1:
            return 0
        payloads.append(rows[:take, HEADER.size:].tobytes())
        heads.extend(zip(station[:take].tolist(), rows[:take, 4].tolist()))
        return take * size

    def _inner_header(self, buf: bytes, start: int, end: int) -> int | None:
        j = buf.find(SYNC, start, end)
        while j >= 0:
            if self._plausible(buf, j):
                return j
            j = buf.find(SYNC, j + 1, end)
        return None

    def _decode(self, payloads: list[bytes], heads: list[tuple[int, int]], replies: list[Reply]) -> StationRecords:
        arr = np.frombuffer(b"".join(payloads), dtype=self.dtype)
        cols = {i: arr[f"i{i}"] for i in self.items if i not in (0, 1)}
        station = [h[0] for h in heads]
        error = [h[1] for h in heads]
        return _records(self.items, station, error, cols, replies)


class AsciiParser:
    """Incremental decoder of ASCII (``F0``) output: one CR/LF-terminated line per station.

    A data line is ``SSe`` (station, error character) then the numbers of the
    output list; ``00`` lines are replies (``00`` + command byte + error
    character + space + text).
    """

    def __init__(self, items: Sequence[int]) -> None:
        self.items = tuple(items)
        self.width = ascii_width(self.items)
        self.errors = 0
        self._lines = Delimited(b"\n", 4096)

    def reset(self) -> None:
        self._lines.reset()

    def feed(self, data: bytes) -> StationRecords:
        lines, overflow = self._lines.feed(data)
        self.errors += overflow
        rows: list[np.ndarray] = []
        station: list[int] = []
        error: list[int] = []
        replies: list[Reply] = []
        for line in lines:
            line = line.rstrip(b"\r")
            if not line:
                continue
            if line[:2] == b"00" and len(line) >= 4:
                replies.append(Reply(line[2], line[3], line[5:]))
                continue
            row = self._data_line(line)
            if row is None:
                self.errors += 1
                line, row = self._recover(line)
                if row is None:
                    continue
            station.append(int(line[:2]))
            error.append(line[2])
            rows.append(row)
        return self._decode(rows, station, error, replies)

    def _recover(self, line: bytes) -> tuple[bytes, np.ndarray | None]:
        """A whole data line at the end of a broken one (a cut line ran into the next)."""
        for j in range(1, len(line) - 3):
            if line[j : j + 2].isdigit():
                row = self._data_line(line[j:])
                if row is not None:
                    return line[j:], row
        return line, None

    def _data_line(self, line: bytes) -> np.ndarray | None:
        if len(line) < 4 or not line[:2].isdigit() or not 1 <= int(line[:2]) <= MAX_STATIONS_WIRE:
            return None
        if not (line[2:3].isspace() or line[2:3].isalpha()) or line[3:4] != b" ":
            return None  # the error character is a letter or space, then the fields
        fields = line[3:].split()
        if len(fields) != self.width:
            return None
        try:
            row = np.array([float(f) for f in fields])
        except ValueError:
            return None
        return row if np.isfinite(row).all() else None

    def _decode(self, rows, station, error, replies) -> StationRecords:
        table = np.array(rows, dtype=np.float64).reshape(len(rows), self.width)
        cols: dict[int, np.ndarray] = {}
        k = 0
        for i in self.items:
            if i in (0, 1):
                continue
            n = ITEMS[i][1]
            col = table[:, k : k + n]
            cols[i] = col if n > 1 else col[:, 0]
            k += n
        return _records(self.items, station, error, cols, replies)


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
        self._last_rx = time.monotonic()
        if self.mode == "continuous":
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
        frames: list[Frame] = []
        while not frames:
            data = self._read_some()
            if data:
                frames = self._decode(data, self.stamp())
            if time.monotonic() >= deadline:
                break
        return frames

    # -- frames -------------------------------------------------------------------
    def _decode(self, data: bytes, t_ns: int) -> list[Frame]:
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
        rec = _concat(self._pending, new) if self._pending is not None else new
        groups, rest = self._group(rec.station.tolist(), rec.frame.tolist())
        self._pending = _take(rec, rest) if rest else None
        frames = self._frames(rec, groups, t_ns) if groups else []
        for k, t in enumerate(self.spread_stamps(len(frames) // 2, t_ns, self._period_ns())):
            frames[2 * k].t_ns = frames[2 * k + 1].t_ns = t
        return frames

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
            out += [self.frame("polhemus/pose", t_ns, seq, pose[i]), Frame("polhemus/counters", t_ns, seq, counters[i])]
        return out

    def _period_ns(self) -> int:
        """The tracker's update period while streaming (records read together are spread by it)."""
        return int(1e9 / (self.rate_hz or TRACKER_RATE_HZ)) if self.mode == "continuous" else 0


def _take(rec: StationRecords, rows: list[int]) -> StationRecords:
    idx = np.asarray(rows, dtype=np.intp)
    return StationRecords(rec.station[idx], rec.error[idx], rec.position[idx], rec.quaternion[idx],
                          rec.timestamp[idx], rec.frame[idx])


def _concat(a: StationRecords, b: StationRecords) -> StationRecords:
    return StationRecords(*(np.concatenate([getattr(a, f), getattr(b, f)])
                            for f in ("station", "error", "position", "quaternion", "timestamp", "frame")))
