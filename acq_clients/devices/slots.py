"""Which records a streaming device that numbers nothing can have sent: its clock's slots.

A device sampling every ``period`` (the CyberGlove without its timestamps) sends record ``s``
of a stream at its slot, ``phase + s * period`` on the host's clock, and no earlier. Its
records carry no number, so garbage on the line shaped like them (all bytes in range) can only
be told apart by count: a read's records must fit the slots elapsed by its read time. The
latest slot a record read at ``r`` can have is ``(r - phase + early) // period``, where
``phase`` is

- the lower envelope of the stored records' ``r - slot * period`` (their promptest reads over
  the last ``WINDOW_NS``), once ``ENVELOPE_READS`` reads stored in that window span
  ``ENVELOPE_SPAN_NS``: it follows the device's crystal, so it stays tight however long a
  stream runs. Fewer would not do: an envelope above the device's phase (none of its reads
  came promptly) rejects the device's records and numbers the next ones too low, and the
  reads a garbage-laden link lets through to be stored are mostly late ones;
- before that, the instant the device was told to start (its first slot cannot come earlier),
  with ``GATE_DRIFT`` allowed on its crystal (``ArrivalGate.bound``).

``early`` (``GRID_EARLY`` of a period) is the envelope's own noise. Records are numbered in
order of arrival from the last stored one and held (``pending``) until the count has been put
to the test:

- A read whose records overrun its latest slot: the records since the last stored one are
  more than the slots they can have. Nothing in a record without a number says which are the
  device's, so all of them are rejected (``overrun``, counted by the caller) and the slots up
  to the read's latest are taken: the next record is numbered after them.
- A read whose newest record lands on its latest slot ("filled") would have overrun had one
  piece of garbage been counted before it, unless it came about a period late with the
  device's next record not yet there. The records of the reads before the ``CONFIRM_READS``-th
  last filled read are stored.
- Reads that all leave room under their latest slot, ``REBASE_READS`` of them over
  ``REBASE_PERIODS`` periods and ``REBASE_MIN_NS`` (under the envelope, or under the start's
  bound while its allowance for the crystal is below ``early``), are no late reads: records
  were lost on the link, or the device paused and went on at another phase. They are numbered
  on by the least room among them (the slots skipped are the records lost: a gap in ``seq``,
  counted as drops; before the first record stored, the stream's start, which took that long).
- What the driver does with records held too long (``age_ns``) without a read to settle
  them is its own (``release`` stores them as the count allows).

On a healthy link no record overruns (a record is never read before its slot), so every
record is stored, ``CONFIRM_READS`` filled reads after it was read (or, when no read settles
it, by the driver's rule for records held too long).
"""

from __future__ import annotations

from collections import deque
from dataclasses import dataclass
from typing import Any

from .devclock import WINDOW_NS, ArrivalGate

GRID_EARLY = 0.1  # of a period: a record read this much before its slot under the envelope is still its
ENVELOPE_SPAN_NS = 1_000_000_000  # stored reads spanning this much host time ...
ENVELOPE_READS = 50  # ... and this many of them in the window make the envelope the phase
CONFIRM_READS = 2  # filled reads after a record's read before it is stored
REBASE_READS = 3  # reads in a row leaving room under their latest slot, ...
REBASE_PERIODS = 4  # ... over this many periods and REBASE_MIN_NS: the count lags the device's slots
REBASE_MIN_NS = 50_000_000  # (reads late by a period each are common at a period of a millisecond)


@dataclass
class Held:
    """One read's records, numbered: slots ``first .. first + n - 1`` (relative to the start)."""

    first: int
    n: int
    now_ns: int  # the gate's clock at the read
    read_ns: int  # the driver's clock at the read
    payload: Any
    room: int  # slots the device's clock leaves after the newest of them

    @property
    def filled(self) -> bool:
        """Whether the newest of them lands on the read's latest slot."""
        return self.room == 0


class SlotGrid:
    """The slot bound of one stream of a device without a counter (see the module docstring)."""

    def __init__(self, gate: ArrivalGate) -> None:
        self.gate = gate
        self.pending: list[Held] = []
        self._low: deque[tuple[int, int]] = deque()  # (read, read - slot time): increasing lows
        self._stored_at: deque[int] = deque()  # the gate's clock at the reads stored in the window
        self._taken = -1  # the last slot stored or given up
        self.late_start = 0  # slots that passed before the stream's first record (numbered from it)

    def start(self) -> None:
        """A stream starts (after ``gate.start``): slots count from its first."""
        self.pending.clear()
        self._low.clear()
        self._stored_at.clear()
        self._taken = -1
        self.late_start = 0

    @property
    def period(self) -> float:
        """The device's period in host ns (its configured one over the replay speed)."""
        return self.gate.period_ns / self.gate.scale

    def latest(self, now_ns: int) -> int:
        """The latest slot a record read at ``now_ns`` (the gate's clock) can have."""
        early = GRID_EARLY * self.period
        last = self.gate.bound(now_ns, int(early)) - 1
        if self._enveloped():
            last = min(last, int((now_ns - self._low[0][1] + early) // self.period))
        return last

    def _enveloped(self) -> bool:
        at = self._stored_at
        return len(at) >= ENVELOPE_READS and at[-1] - at[0] >= ENVELOPE_SPAN_NS

    def feed(self, n: int, now_ns: int, read_ns: int, payload: Any) -> tuple[list[Held], int]:
        """A read of ``n`` records: the reads now stored, and how many records were rejected."""
        if n <= 0:
            return [], 0
        last = self.latest(now_ns)
        first = (self.pending[-1].first + self.pending[-1].n) if self.pending else self._taken + 1
        if first + n - 1 > last:
            rejected = n + sum(h.n for h in self.pending)
            self.pending.clear()
            self._taken = max(self._taken, last)
            return [], rejected
        self.pending.append(Held(first, n, now_ns, read_ns, payload, last - (first + n - 1)))
        self._rebase()
        filled = [i for i, h in enumerate(self.pending) if h.filled]
        if len(filled) < CONFIRM_READS:
            return [], 0
        return self._store(filled[-CONFIRM_READS]), 0

    def _rebase(self) -> None:
        """Number on the reads since the last filled one if they are no late reads (module docstring)."""
        tail: list[Held] = []
        for h in reversed(self.pending):
            if h.filled:
                break
            tail.append(h)
        if len(tail) < REBASE_READS or tail[0].now_ns - tail[-1].now_ns < max(REBASE_PERIODS * self.period, REBASE_MIN_NS):
            return
        # Room under the start's bound alone may be its allowance for a fast crystal: only while
        # that is within the grid's own tolerance is it a lag of the count.
        if not self._enveloped() and self.gate.allowance_ns(tail[0].now_ns) > GRID_EARLY * self.period:
            return
        skip = min(h.room for h in tail)
        if self._taken < 0 and tail[-1] is self.pending[0]:  # nothing before them: the stream began late
            self.late_start += skip
        for h in tail:
            h.first += skip
            h.room -= skip

    def age_ns(self, now_ns: int) -> int:
        """How long the oldest record held has been (0: none)."""
        return now_ns - self.pending[0].now_ns if self.pending else 0

    def release(self) -> list[Held]:
        """Everything held, as the count allows (no read has put it to the test)."""
        return self._store(len(self.pending))

    def _store(self, upto: int) -> list[Held]:
        out, self.pending = self.pending[:upto], self.pending[upto:]
        for h in out:
            v = h.now_ns - int(round((h.first + h.n - 1) * self.period))
            while self._low and self._low[-1][1] >= v:
                self._low.pop()
            self._low.append((h.now_ns, v))
            self._stored_at.append(h.now_ns)
            while self._low[0][0] < h.now_ns - WINDOW_NS:
                self._low.popleft()
            while self._stored_at[0] < h.now_ns - WINDOW_NS:
                self._stored_at.popleft()
            self._taken = h.first + h.n - 1
        return out
