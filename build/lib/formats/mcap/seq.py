"""64-bit sample counters over the 32-bit MCAP message sequence.

The MCAP ``sequence`` field holds the low 32 bits of ``seq``. A reader
rebuilds the full value per stream: a drop of more than 2**31 from one
message to the next is a wrap into the next 2**32 epoch. Where that rule
would give the wrong value (the first message of a stream at or above 2**32,
negative counters, jumps of 2**32 or more) the writer starts a new chunk and
puts a ``handle.seq_base`` metadata record with the exact value right before
it; the reader restarts its count from there.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

META_SEQ_BASE = "handle.seq_base"
_WRAP = 1 << 32
_HALF = 1 << 31


@dataclass
class SeqState:
    """Per-stream unwrap state: the current epoch and the last low 32 bits seen."""

    epoch: int = 0
    last: int | None = None

    def rebase(self, seq: int) -> None:
        """Make ``seq`` the next full value (a ``handle.seq_base`` record)."""
        self.epoch = (seq - (seq & 0xFFFFFFFF)) >> 32
        self.last = None

    def unwrap(self, low: np.ndarray) -> np.ndarray:
        """Full int64 values of the 32-bit ``low`` sequence numbers; advances the state."""
        s = low.astype(np.int64)
        if len(s) == 0:
            return s
        if self.last is not None and int(s[0]) - self.last < -_HALF:
            self.epoch += 1
        wraps = (np.flatnonzero(np.diff(s) < -_HALF) + 1).tolist()
        self.last = int(s[-1])
        if self.epoch:
            s += _epoch_offset(self.epoch)  # int64 arithmetic wraps like the counters themselves
        for k in wraps:
            s[k:] += _WRAP
            self.epoch += 1
        return s

    def accept_one(self, seq: int) -> bool:
        """Advance over one value if the rule reproduces it (the per-frame fast path)."""
        low = seq & 0xFFFFFFFF
        epoch = self.epoch
        if self.last is not None and low - self.last < -_HALF:
            epoch += 1
        full = low + ((epoch & 0xFFFFFFFF) << 32)
        if full >= 1 << 63:  # as int64
            full -= 1 << 64
        if full != seq:
            return False
        self.epoch, self.last = epoch, low
        return True

    def accept(self, seq: np.ndarray) -> int:
        """Advance over the leading values of ``seq`` that the rule reproduces; returns how many."""
        trial = SeqState(self.epoch, self.last)
        got = trial.unwrap(seq & 0xFFFFFFFF)
        bad = np.flatnonzero(got != seq)
        n = int(bad[0]) if len(bad) else len(seq)
        if n == len(seq):
            self.epoch, self.last = trial.epoch, trial.last
        elif n:
            self.unwrap(seq[:n] & 0xFFFFFFFF)
        return n


def _epoch_offset(epoch: int) -> np.int64:
    """``epoch * 2**32`` as a (wrapping) int64."""
    off = (epoch & 0xFFFFFFFF) << 32
    return np.int64(off - (1 << 64) if off >= 1 << 63 else off)
