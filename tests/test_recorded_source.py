"""A recording as a signal source: exact values in order, recorded timing, clear errors."""

import numpy as np
import pytest

from acq_common.errors import ReplayError
from acq_synthetic.signals import SignalSource
from formats.meta import Header
from formats.recording import Recording, StreamData
from replay.recorded import RecordedSource


def _cube(n=50, seed=3):
    src = SignalSource("rubik", seed=seed)
    t_s = np.sort(np.random.default_rng(seed).uniform(0, 1, n))
    t_s[n // 2] = t_s[n // 2 + 1]  # two samples with one timestamp must stay distinct
    t_ns = 1_700_000_000_000_000_000 + np.rint(t_s * 1e9).astype(np.int64)
    streams = {
        name: StreamData(name, t_ns, np.arange(n), src.block(name, t_s))
        for name in ("rubik/taxels", "rubik/accel")
    }
    return Recording("cube.mcap", "mcap", Header(device="rubik", streams=list(streams)), streams=streams)


@pytest.mark.parametrize("speed", [1.0, 10.0])
def test_replays_every_value_in_order_at_recorded_times(speed):
    rec = _cube()
    src = RecordedSource(rec, speed=speed)
    taxels = rec.streams["rubik/taxels"]
    times = []
    k = 0
    while (t := src.schedule(k)) is not None:
        times.append(t)
        assert np.array_equal(src.block("rubik/taxels", np.array([t]))[0], taxels.values[k])
        assert np.array_equal(src.block("rubik/accel", np.array([t]))[0], rec.streams["rubik/accel"].values[k])
        k += 1
    assert k == len(taxels)
    expected = (taxels.t_ns - taxels.t_ns[0]) / 1e9 / speed
    assert np.allclose(times, expected, atol=1e-12)
    assert src.duration_s == pytest.approx(expected[-1])


def test_off_schedule_polls_do_not_consume_samples():
    rec = _cube(10)
    src = RecordedSource(rec)
    taxels = rec.streams["rubik/taxels"].values
    assert np.array_equal(src.block("rubik/taxels", np.array([123.4]))[0], taxels[0])  # a poll
    assert np.array_equal(src.block("rubik/taxels", np.array([src.schedule(0)]))[0], taxels[0])
    assert np.array_equal(src.block("rubik/taxels", np.array([99.0]))[0], taxels[1])  # a poll: peeks the next
    assert np.array_equal(src.block("rubik/taxels", np.array([src.schedule(1)]))[0], taxels[1])


def test_a_restarted_schedule_replays_from_the_start():
    rec = _cube(10)
    src = RecordedSource(rec)
    taxels = rec.streams["rubik/taxels"].values
    for k in range(6):
        src.block("rubik/taxels", np.array([src.schedule(k)]))
    for k in range(10):  # streaming restarted: k counts from 0 again
        assert np.array_equal(src.block("rubik/taxels", np.array([src.schedule(k)]))[0], taxels[k])


def test_errors_name_the_file():
    rec = _cube(5)
    src = RecordedSource(rec)
    with pytest.raises(ReplayError, match="cube.mcap: no stream rubik/nothing"):
        src.block("rubik/nothing", np.array([0.0]))
    with pytest.raises(ReplayError, match="cube.mcap: rubik/taxels has no sample left"):
        src.block("rubik/taxels", np.array([src.schedule(k) for k in range(5)] + [9.0]))
    src.block("rubik/taxels", np.array([src.schedule(k) for k in range(5)]))
    last = rec.streams["rubik/taxels"].values[-1]
    assert np.array_equal(src.block("rubik/taxels", np.array([9.0]))[0], last)  # a poll after the end
    with pytest.raises(ReplayError, match="speed must be positive"):
        RecordedSource(rec, speed=0)
    empty = Recording("e.xml", "xml", rec.header, streams={n: StreamData.concat(n, []) for n in rec.streams})
    with pytest.raises(ReplayError, match="e.xml: no samples to replay"):
        RecordedSource(empty)


def _can(t_ns: np.ndarray, seq: np.ndarray, device_clock: bool) -> Recording:
    from formats.meta import ClockRecord

    src = SignalSource("sensing_can", seed=1)
    t_s = (t_ns - t_ns[0]) / 1e9
    streams = {name: StreamData(name, t_ns, seq, src.block(name, t_s)) for name in ("sensing_can/taxels", "sensing_can/accel")}
    clock = [ClockRecord(kind="device", t_ns=int(t_ns[0]), offset_ns=0, error_ns=50_000)] if device_clock else []
    return Recording("can.mcap", "mcap", Header(device="sensing_can", streams=list(streams)), streams=streams, clock=clock)


def test_a_device_clocked_stream_is_replayed_on_its_counter():
    # the recorded instants are the host's estimate of the counter's (a 0.3 ms wobble, a lost
    # sample at 40): the replay sends at the counter's own pace, the mean period of the recording
    rng = np.random.default_rng(2)
    seq = np.r_[np.arange(40), np.arange(41, 100)]
    t_ns = 1_700_000_000_000_000_000 + seq * 10_000_000 + rng.integers(-300_000, 300_000, len(seq))
    steady = (seq - seq[0]) * (t_ns[-1] - t_ns[0]) / (seq[-1] - seq[0]) / 1e9
    on_counter = RecordedSource(_can(t_ns, seq, device_clock=True), speed=10)
    assert np.allclose([on_counter.schedule(k) for k in range(len(seq))], steady / 10, atol=1e-12)
    as_recorded = RecordedSource(_can(t_ns, seq, device_clock=False))  # stamped at its reads: no counter
    assert np.allclose([as_recorded.schedule(k) for k in range(len(seq))], (t_ns - t_ns[0]) / 1e9, atol=1e-12)
    t_ns[60:] += 200_000_000  # the counter did not count a 0.2 s outage: the recorded times hold
    jumped = RecordedSource(_can(t_ns, seq, device_clock=True))
    assert np.allclose([jumped.schedule(k) for k in range(len(seq))], (t_ns - t_ns[0]) / 1e9, atol=1e-12)
