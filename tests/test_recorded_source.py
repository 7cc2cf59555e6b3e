"""A recording as a signal source: exact values in order, recorded timing, clear errors."""

import numpy as np
import pytest

from formats.meta import Header
from formats.recording import Recording, StreamData
from replay.recorded import RecordedSource
from acq_common.errors import ReplayError
from synthetic.signals import SignalSource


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
