"""The plain CyberGlove's records judged by their values: no hand moves a quarter of its sensors
by tens of counts in one glove period, and back in the next.

The glove without its timestamps numbers nothing, so its clock can only bound how many records
arrive (``devclock.ArrivalGate``), never say which are its own: a record-shaped piece of garbage
whose bytes it could send fits that bound whenever a record came late, or once the bound's
crystal allowance has grown past a period. A hand tells them apart instead. The distance of two
records is the upper quartile over the sensors of their difference (:func:`distance`: unlike
the median, it keeps records made of the glove's delimiter bytes, ``S`` = 83 and ``G`` = 71,
from passing as a resting hand, whose sensors sit near those values, and it still ignores a few
sensors that jump alone). A record close to the last one accepted is accepted at once (healthy
data waits for nothing); one far from it is held until the records after it show what it was
(:class:`StepJudge`, docs/devices.md).
"""

from __future__ import annotations

from dataclasses import dataclass, field
from operator import sub

import numpy as np

# A quarter of a hand's sensors never move this fast (counts per second). A sensor byte spans its
# joint's range of motion, about half a degree per count; the fastest voluntary finger motions
# peak near 1000-2000 degrees per second in a few joints, and a fist closed as fast as a hand can
# moves its flexion sensors near 1000 counts per second at the peak, the others (abductions, the
# thumb's roll, the palm's arch, the wrist) far slower. At 100 Hz that is 20 counts per period;
# the simulators' hand steps by 3 at most (acq_synthetic.signals) and a look-alike with random
# bytes lies about 60 counts off.
MAX_STEP_PER_S = 2000.0
# Beyond this step per period (a glove slower than ~67 Hz) a random record falls within the
# limit too often to tell, and a fast hand's honest step may exceed it: the rule is off there.
MAX_STEP_COUNTS = 30.0
HOLD_RECORDS = 8  # records held without evidence either way are accepted past this many ...
HOLD_PERIODS = 5  # ... or once the oldest was read this many glove periods ago, and no less than
HOLD_QUIET_NS = 500_000_000  # this long: a loaded host or a radio link holds records back that long


def distance(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Upper quartile over the last axis of ``|a - b|`` (records of sensor bytes; broadcasts):
    the ``3n // 4``-th smallest of n (the 17th of 22), so a distance past a limit says that more
    than a quarter of the sensors (6 of 22) moved past it."""
    d = np.abs(a.astype(np.int16) - b.astype(np.int16))
    k = 3 * d.shape[-1] // 4
    return np.partition(d, k, axis=-1)[..., k]


def _far(a: list[int], b: list[int], limit: float) -> bool:
    """Whether :func:`distance` of two records (lists of sensor bytes) is past ``limit``: the same
    number in plain Python, which costs less than numpy's calls on one record of 22 bytes."""
    return sorted(map(abs, map(sub, a, b)))[3 * len(a) // 4] > limit


def step_limit(period_ns: int) -> float | None:
    """The largest plausible step (:func:`distance`) in one glove period, or None (the rule is off: no
    period known, or one so long that a hand's honest step can be as large as garbage's)."""
    if period_ns <= 0:
        return None
    limit = MAX_STEP_PER_S * period_ns / 1e9
    return limit if limit <= MAX_STEP_COUNTS else None


@dataclass
class Accepted:
    """Records accepted from one read, in order: their rows and that read's times."""

    read_ns: int  # the client clock at the read (stamps and the device clock fit)
    gate_ns: int  # the arrival gate's clock at the read
    rows: list[np.ndarray] = field(default_factory=list)


@dataclass
class _Held:
    row: np.ndarray
    read_ns: int
    gate_ns: int


class StepJudge:
    """Accepts, holds or rejects a plain glove's records by their step from the last accepted.

    ``limit``: the plausible step, by :func:`distance` (None: everything is accepted at once); ``width``: the
    columns of a row that are sensors (a status byte may follow); ``hold_ns``: host time a held
    record waits for evidence (the gate's raw clock: no slew of the system clock moves it).
    :meth:`judge` takes one read's rows and returns what it accepted (each group with its read's
    times) and how many it rejected as implausible.
    """

    def __init__(self, limit: float | None, width: int, hold_ns: int) -> None:
        self.limit, self.width, self.hold_ns = limit, width, hold_ns
        self.last: np.ndarray | None = None  # the last accepted record's sensors
        self._last_values: list[int] | None = None  # ``last`` as a list, when the plain path made it
        self.held: list[_Held] = []

    def reset(self) -> None:
        """A new stream: no record to compare with (what is held must have been taken first)."""
        self.last, self._last_values, self.held = None, None, []

    def judge(self, rows: np.ndarray, read_ns: int, gate_ns: int) -> tuple[list[Accepted], int]:
        """Rows read together at ``read_ns`` (``gate_ns`` on the gate's clock), in order."""
        out: list[Accepted] = []
        if self.limit is None:
            if len(rows):
                out.append(Accepted(read_ns, gate_ns, list(rows)))
            return out, 0
        rejected, i = 0, 0
        while i < len(rows):
            i = self._run_of_steady(rows, i, read_ns, gate_ns, out)
            if i < len(rows):
                rejected += self._suspect(_Held(rows[i], read_ns, gate_ns), out)
                i += 1
        if self.held and (len(self.held) > HOLD_RECORDS or gate_ns - self.held[0].gate_ns > self.hold_ns):
            out += self.release()
        return out, rejected

    def expire(self, gate_ns: int) -> list[Accepted]:
        """A read that brought nothing at ``gate_ns`` (the gate's clock): held records past their
        wait are accepted."""
        if self.held and gate_ns - self.held[0].gate_ns > self.hold_ns:
            return self.release()
        return []

    def release(self) -> list[Accepted]:
        """Every held record, accepted in order (no evidence against it: real data is kept)."""
        out: list[Accepted] = []
        for h in self.held:
            self._accept(h, out)
        self.held = []
        return out

    def _run_of_steady(self, rows: np.ndarray, i: int, read_ns: int, gate_ns: int, out: list[Accepted]) -> int:
        """Accept rows ``i..`` while each is close to the one before (one numpy pass); returns
        the index of the first that is not (or the end)."""
        limit = self.limit
        if self.held or self.last is None or limit is None:  # (no limit: :meth:`judge` takes all)
            return i
        if i == len(rows) - 1:  # one record left (a read of one: the usual case)
            row = rows[i]
            sensors = row[: self.width]
            values = sensors.tolist()
            if _far(values, self.last.tolist() if self._last_values is None else self._last_values, limit):
                return i
            self._group(read_ns, gate_ns, out).rows.append(row)
            self.last, self._last_values = sensors, values
            return i + 1
        sensors = rows[i:, : self.width]
        prev = np.concatenate([self.last[None, :], sensors[:-1]])
        far = np.flatnonzero(distance(sensors, prev) > limit)
        j = i + (int(far[0]) if len(far) else len(sensors))
        if j > i:
            self._group(read_ns, gate_ns, out).rows.extend(rows[i:j])
            self.last, self._last_values = rows[j - 1, : self.width], None
        return j

    def _suspect(self, x: _Held, out: list[Accepted]) -> int:
        """Judge one record that is not a steady step from the last accepted; returns how many
        held records it showed to be implausible."""
        sensors = x.row[: self.width]
        if self.last is not None and distance(sensors, self.last) <= self.limit:
            dropped = len(self.held)  # the hand was where it was: what came between is no hand's
            self.held = []
            self._accept(x, out)
            return dropped
        if self.held:
            near = np.flatnonzero(distance(np.stack([h.row[: self.width] for h in self.held]), sensors) <= self.limit)
            if len(near):  # the signal really moved: the held record it continues, then this one
                h = self.held[int(near[-1])]
                dropped = len(self.held) - 1
                self.held = []
                self._accept(h, out)
                self._accept(x, out)
                return dropped
        self.held.append(x)
        return 0

    def _accept(self, h: _Held, out: list[Accepted]) -> None:
        self._group(h.read_ns, h.gate_ns, out).rows.append(h.row)
        self.last, self._last_values = h.row[: self.width], None

    @staticmethod
    def _group(read_ns: int, gate_ns: int, out: list[Accepted]) -> Accepted:
        if not out or out[-1].read_ns != read_ns or out[-1].gate_ns != gate_ns:
            out.append(Accepted(read_ns, gate_ns, []))
        return out[-1]
