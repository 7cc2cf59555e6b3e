"""The plain glove's records judged by their steps (acq_clients/devices/glove_steps.py): the
driver on a fake clock, fed the simulators' hand and look-alikes of the simulator's kind."""

from __future__ import annotations

import numpy as np

from acq_clients.devices.cyberglove import CyberGlove
from acq_clients.devices.devclock import ArrivalGate
from acq_clients.devices.glove_steps import HOLD_RECORDS, StepJudge, distance, step_limit
from acq_synthetic.signals import SignalSource
from acq_wire.cyberglove import GloveParser

N = 22
PERIOD_NS = 10_000_000  # 100 Hz
T0 = 1_700_000_000_000_000_000


class FakeClock:
    def __init__(self) -> None:
        self.t = 0

    def __call__(self) -> int:
        return self.t


def _glove(period_ns: int = PERIOD_NS) -> CyberGlove:
    dev = CyberGlove(port="")
    dev.gate = ArrivalGate(clock=FakeClock())
    dev.gate.start(period_ns)
    dev.parser = GloveParser(N)
    dev._period_ns = period_ns
    return dev


def _record(values: np.ndarray) -> bytes:
    return b"S" + np.clip(values, 1, 254).astype(np.uint8).tobytes() + b"\x00"


def _hand(seconds: float, rate: float = 100.0) -> np.ndarray:
    t = np.arange(int(seconds * rate)) / rate
    return np.clip(SignalSource("cyberglove").block("cyberglove/joints", t), 1, 254).astype(np.uint8)


def _read(dev: CyberGlove, data: bytes, at_ns: int) -> list:
    dev.gate.clock.t = at_ns
    return dev._decode(data, T0 + at_ns)


def test_a_long_plain_run_stores_no_lookalike_once_the_gates_room_has_grown():
    """30 s at 100 Hz, each record read up to 0.4 periods late. After 10 s the gate's 500 ppm
    leave room for one record more than the glove sent, and from 15 s on a look-alike (22 random
    bytes) comes before every third record: none is stored, every real record is, numbered
    without a gap. The hand also jumps by 60 counts at 12 s and at 20 s (a step no hand makes,
    but the records after it go on from it): kept. Twenty records of no hand at all (each far
    from the last: a sensor cable gone bad) at 25 s are kept for want of evidence, as each
    HOLD_RECORDS + 1 of them are held; those still held when the hand is back lie between two of
    its records, and are rejected as a look-alike is."""
    rng = np.random.default_rng(3)
    hand = _hand(30.0).astype(int)
    hand[1200:] += 60
    hand[2000:] -= 60
    hand[2500:2520] = rng.integers(1, 255, (20, N))
    hand = np.clip(hand, 1, 254)
    dev = _glove()
    frames, lookalikes = [], 0
    for k, values in enumerate(hand):
        noise = b""
        if k >= 1500 and k % 3 == 0 and not 2500 <= k < 2522:
            noise, lookalikes = _record(rng.integers(1, 256, N)), lookalikes + 1
        frames += _read(dev, noise + _record(values), k * PERIOD_NS + int(rng.integers(0, 4 * PERIOD_NS // 10)))
    dev._stop()
    frames += dev.release_held()
    late = 20 % (HOLD_RECORDS + 1)
    kept = np.concatenate([hand[: 2520 - late], hand[2520:]])
    assert [f.values.tobytes() for f in frames] == [_record(v)[1:-1] for v in kept]
    assert [f.seq for f in frames] == list(range(len(kept))) and dev.stats.dropped == 0
    value_range = dev.stats.rejected.get("value_range", 0)  # (a look-alike with a 255 in it)
    assert dev.stats.rejected.get("implausible", 0) + value_range == lookalikes + late, dev.stats.rejected
    assert set(dev.stats.rejected) <= {"implausible", "value_range"}, dev.stats.rejected


def test_lookalikes_use_up_no_room_of_the_gate():
    """Reads every five periods, each bringing the five records the glove sent meanwhile, each
    after a look-alike: the gate's bound has room for the five, and they are all stored (the
    look-alikes rejected first use up nothing of it: before, the gate kept the newest five of ten
    and so stored two look-alikes and rejected two real records)."""
    rng = np.random.default_rng(5)
    hand = _hand(4.0)
    dev = _glove()
    frames = []
    for j in range(len(hand) // 5):  # at (5j + 4) periods the glove has sent records 0 .. 5j + 4
        data = b"".join(_record(rng.integers(1, 255, N)) + _record(v) for v in hand[5 * j : 5 * j + 5])
        frames += _read(dev, data, (5 * j + 4) * PERIOD_NS)
    assert [f.values.tobytes() for f in frames] == [v.tobytes() for v in hand]
    assert [f.seq for f in frames] == list(range(len(hand)))
    assert dev.stats.rejected == {"implausible": len(hand)}, dev.stats.rejected


def test_a_record_is_held_only_while_no_evidence_came():
    """A far record is held; records that stay far keep it held up to HOLD_RECORDS, then all
    are accepted in order; a quiet line releases it once its wait has passed, a stop at once."""
    judge = StepJudge(20.0, N, hold_ns=500)
    rest = np.full((1, N), 100, np.uint8)
    accepted, rejected = judge.judge(rest, 0, 0)
    assert not accepted and rejected == 0 and len(judge.held) == 1  # the stream's first: nothing to compare with
    accepted, _ = judge.judge(rest + 1, 1, 1)
    assert [len(g.rows) for g in accepted] == [1, 1] and not judge.held  # its next confirms it (own read times)
    far = np.random.default_rng(0).integers(1, 255, (HOLD_RECORDS, N)).astype(np.uint8)
    accepted, _ = judge.judge(far, 2, 2)
    assert not accepted and len(judge.held) == HOLD_RECORDS
    accepted, _ = judge.judge(far[:1] // 3 + 170, 3, 3)
    assert sum(len(g.rows) for g in accepted) == HOLD_RECORDS + 1 and not judge.held
    judge.judge(rest, 4, 4)
    assert judge.expire(400) == [] and len(judge.held) == 1
    assert [g.read_ns for g in judge.expire(505)] == [4] and not judge.held
    judge.judge(rest + 90, 600, 600)
    assert [len(g.rows) for g in judge.release()] == [1]


def test_a_slow_glove_takes_every_step_at_once():
    """At 10 Hz a hand's honest step can be as large as garbage's: the rule is off and a record
    waits for nothing (the arrival gate still bounds them). At 100 Hz the limit is 20 counts."""
    assert step_limit(100_000_000) is None and step_limit(0) is None
    assert step_limit(PERIOD_NS) == 20.0
    dev = _glove(100_000_000)
    rows = [np.full(N, 30 + 50 * (k % 3)) for k in range(6)]
    frames = []
    for k, v in enumerate(rows):
        frames += _read(dev, _record(v), k * 100_000_000)
        assert len(frames) == k + 1  # each read's record at once
    assert not dev.stats.rejected


def test_the_simulators_hand_never_nears_the_limit():
    """The simulators' hand (acq_synthetic.signals; recorded demo sessions replay it) steps a
    quarter of the limit at most, at the glove's fastest rate (where the limit is smallest) too."""
    for rate in (150.0, 100.0, 70.0):
        hand = _hand(20.0, rate)
        limit = step_limit(int(1e9 / rate))
        assert limit is not None and float(distance(hand[1:], hand[:-1]).max()) <= limit / 4, rate
