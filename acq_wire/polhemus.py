"""The Polhemus Liberty protocol: output items, binary and ASCII records, parsers, and orientation conversions.

The driver (:mod:`acq_clients.devices.polhemus`) and the simulator
(:mod:`replay.sim_polhemus`) both speak it from here.
"""

from __future__ import annotations

import struct
from dataclasses import dataclass, field
from typing import Sequence

import numpy as np

from acq_common.errors import LibertyConfigError

from .delimited import Delimited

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
    # Line noise decodes to any float bits, signalling NaNs among them: :func:`implausible` judges
    # them, and numpy's warning on casting them would only fill a client's log.
    with np.errstate(invalid="ignore", over="ignore"):
        return _columns(items, station, error, cols, replies)


def _columns(items: Sequence[int], station, error, cols: dict[int, np.ndarray], replies) -> StationRecords:
    n = len(station)
    pos = cols.get(2, cols.get(3))
    if 7 in cols:
        quat = cols[7].astype(np.float64)
    elif 4 in cols or 5 in cols:
        quat = euler_to_quat(cols[4] if 4 in cols else cols[5])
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


MAX_RANGE_CM = 500.0  # the tracker reads 0.5-2 m from its source: a position 5 m off is none it sends
QUAT_NORM_TOL = 0.01  # its quaternions are unit ones (float32 rounding is far below this)


def implausible(rec: StationRecords, active: Sequence[int]) -> list[str]:
    """Per station record (positions in cm), why the tracker cannot have sent it ("": it may
    have): a station not active (``station``), a position not finite or beyond
    :data:`MAX_RANGE_CM`, or a quaternion not of unit length (``value_range``)."""
    pos_ok = np.isfinite(rec.position).all(axis=1) & (np.abs(rec.position) <= MAX_RANGE_CM).all(axis=1)
    q = rec.quaternion
    no_q = np.isnan(q).all(axis=1)
    with np.errstate(invalid="ignore", over="ignore"):
        q_ok = no_q | (np.abs(np.sqrt((q * q).sum(axis=1)) - 1.0) <= QUAT_NORM_TOL)
    on = np.isin(rec.station, list(active))
    return ["" if ok else ("station" if not a else "value_range")
            for ok, a in zip((pos_ok & q_ok & on).tolist(), on.tolist())]


def take_records(rec: StationRecords, rows: list[int]) -> StationRecords:
    idx = np.asarray(rows, dtype=np.intp)
    return StationRecords(rec.station[idx], rec.error[idx], rec.position[idx], rec.quaternion[idx],
                          rec.timestamp[idx], rec.frame[idx])


def concat_records(a: StationRecords, b: StationRecords) -> StationRecords:
    def cat(f: str) -> np.ndarray:
        return np.concatenate([getattr(a, f), getattr(b, f)])

    return StationRecords(cat("station"), cat("error"), cat("position"), cat("quaternion"), cat("timestamp"), cat("frame"))


def identity_text(serial: str = "SIM-0001", firmware: str = "1.0") -> str:
    """The tracker's answer to Ctrl-V (model, firmware, serial number; one line).

    The driver records it as the unit's identity, with the active stations:
    another serial number after a reconnect is another tracker.
    """
    return f"Polhemus Liberty 240/8 (simulated), handle-acq firmware {firmware}, serial {serial}"
