"""The replay check itself: what it passes, and that it reports each kind of difference."""

import numpy as np
import pytest

from formats.recording import StreamData
from replay.session_replay import TIMING_TOLERANCE_MS, compare_stream

NAME = "cyberglove/joints"
PERIOD_NS = 10_000_000
N = 1000


def original(seed: int = 0) -> StreamData:
    rng = np.random.default_rng(seed)
    jitter = rng.integers(0, 300_000, N)  # read-time stamps carry some jitter
    t = 1_800_000_000_000_000_000 + np.arange(N, dtype=np.int64) * PERIOD_NS + jitter
    values = rng.integers(0, 255, (N, 22)).astype(np.uint8)
    return StreamData(NAME, t, np.arange(N, dtype=np.int64), values)


def replayed(a: StreamData, *, speed: float = 1.0, shift_ns: int = 5_000_000_000,
             late_ns: dict[int, int] | None = None) -> StreamData:
    """``a`` as a faithful replay records it: later, intervals divided by ``speed``, some samples late."""
    t = a.t_ns[0] + shift_ns + ((a.t_ns - a.t_ns[0]) / speed).astype(np.int64)
    for k, late in (late_ns or {}).items():
        t[k] += late
    return StreamData(NAME, t, a.seq.copy(), a.values.copy())


def check(a, b, speed=1.0):
    return compare_stream(1, "glove", NAME, a, b, speed)


@pytest.mark.parametrize("speed", [1.0, 10.0])
def test_a_faithful_replay_passes_whatever_its_start_and_speed(speed):
    a = original()
    c = check(a, replayed(a, speed=speed), speed)
    assert c.problems == [] and c.values_equal and c.original == c.replayed == N
    assert c.timing_p99_ms < 0.001


def test_a_few_late_samples_are_reported_as_the_maximum_but_pass():
    a = original()
    c = check(a, replayed(a, late_ns={100: 40_000_000, 500: 8_000_000}))  # 2 of 1000: under 1 %
    assert c.problems == []
    assert c.timing_max_ms == pytest.approx(40.0, abs=0.01)


def test_a_stall_is_reported_with_its_instant():
    a = original()
    # 80 ms of stall: the 20 samples from 5 s on late by 80 ms falling to 0 (2 % of the stream)
    late = {500 + k: 80_000_000 - 4_000_000 * k for k in range(20)}
    c = check(a, replayed(a, late_ns=late))
    assert len(c.problems) == 1, c.problems
    problem = c.problems[0]
    assert problem.startswith(f"glove {NAME}: relative timing off by ")
    assert "max 80.00 ms at 5.0" in problem and "s into the replayed stream" in problem
    assert f"{sum(v > TIMING_TOLERANCE_MS * 1e6 for v in late.values())} samples over" in problem
    assert c.timing_p99_ms > TIMING_TOLERANCE_MS


def test_a_slower_replay_is_reported():
    a = original()
    c = check(a, replayed(a, speed=0.99))  # 1 % slow: 100 ms behind by the end
    assert c.problems and "relative timing off" in c.problems[0]


def test_changed_values_are_reported_with_the_first_sample():
    a = original()
    b = replayed(a)
    b.values[[321, 700]] ^= 1
    c = check(a, b)
    assert not c.values_equal
    assert c.problems == [f"glove {NAME}: values differ in 2 samples (first at sample 321)"]


def test_missing_samples_and_streams_are_reported():
    a = original()
    b = replayed(a)
    short = StreamData(NAME, b.t_ns[:-3], b.seq[:-3], b.values[:-3])
    assert check(a, short).problems == [f"glove {NAME}: {N} samples recorded, {N - 3} replayed"]
    assert check(a, None).problems == [f"glove {NAME}: stream missing in replay"]


def test_a_replay_is_held_to_the_recorded_device_clock_not_to_its_estimate():
    # the original's stamps ran 3 ms late for 2 % of the stream (its host's fit saw only late
    # reads then); its counter did not: a replay exact on the counter passes, and the table
    # says how far the original's own stamps lay from its clock
    a = original()
    counter = a.t_ns[0] + np.arange(N, dtype=np.int64) * PERIOD_NS
    a = StreamData(NAME, counter.copy(), a.seq, a.values)
    a.t_ns[300:320] += 3_000_000
    b = replayed(StreamData(NAME, counter, a.seq, a.values))
    assert check(a, b).problems  # against the estimate: 3 ms for 2 %
    c = compare_stream(1, "glove", NAME, a, b, 1.0, reference_ns=counter)
    assert c.problems == [] and c.timing_p99_ms < 0.001
    assert c.recorded_p99_ms == pytest.approx(3.0, abs=0.01)
