"""Offset estimation (4-timestamp math, min-delay filter) and the alignment fit."""

import numpy as np
import pytest
from hypothesis import given
from hypothesis import strategies as st

from acq_clients.clocksync import Probe, estimate, probe_burst, skewed_clock
from acq_common.errors import AlignmentError, ClockSyncError
from formats.meta import ClockRecord, Header
from formats.recording import Recording, StreamData
from importers.align import align_recording, fit_clock


def test_probe_math_by_hand():
    # client is 100 ahead of the coordinator; 10 out, 30 back, 5 in the server
    p = Probe(t1=1000, t2=1000 - 100 + 10, t3=1000 - 100 + 15, t4=1000 + 10 + 5 + 30)
    assert p.delay_ns == 40
    assert p.offset_ns == -110  # asymmetric path: off by (30-10)/2 = 10, within delay/2 = 20


@given(
    offset=st.integers(-10**12, 10**12),
    legs=st.lists(st.tuples(st.integers(0, 10**7), st.integers(0, 10**7), st.integers(0, 10**6)), min_size=1, max_size=20),
)
def test_true_offset_always_within_error_bound(offset, legs):
    probes = []
    t = 10**18
    for out, back, server in legs:
        t1 = t
        t2 = t1 + out + offset
        t3 = t2 + server
        t4 = t1 + out + server + back
        probes.append(Probe(t1, t2, t3, t4))
        t = t4 + 1000
    est = estimate(probes)
    assert abs(est.offset_ns - offset) <= est.error_ns
    assert est.delay_ns == min(p.delay_ns for p in probes)


def test_min_delay_probe_wins_and_bad_probes_are_dropped():
    good = Probe(0, 505, 505, 10)  # delay 10, offset 500
    slow = Probe(100, 900, 900, 1100)  # delay 1000
    impossible = Probe(0, 0, 0, -5)
    est = estimate([slow, good, impossible])
    assert (est.offset_ns, est.delay_ns, est.error_ns, est.n) == (500, 10, 5, 2)
    with pytest.raises(ClockSyncError, match="no usable clock probe"):
        estimate([impossible])


def test_probe_burst_against_a_skewed_clock():
    import time

    client = skewed_clock(offset_ns=250_000_000, drift_ppm=50.0)

    def exchange():
        t = time.time_ns()
        return t, t

    est = probe_burst(exchange, client, count=16)
    assert abs(est.offset_ns - (-250_000_000)) < 1_000_000  # same machine: only the skew remains
    assert est.error_ns < 1_000_000


def _scripted(delays_ns: list[int]):
    """An exchange and a clock whose probes take ``delays_ns`` in turn (coordinator clock = client's)."""
    now = [10**15]
    left = list(delays_ns)

    def clock() -> int:
        return now[0]

    def exchange():
        d = left.pop(0)
        t2 = now[0] + d // 2
        now[0] += d
        return t2, t2

    return exchange, clock, left


def test_probe_burst_ends_once_a_probe_is_quick_enough():
    exchange, clock, left = _scripted([900, 700, 200, 800, 100, 600, 500, 400])
    seen = []
    est = probe_burst(exchange, clock, count=8, enough_ns=250, on_probe=lambda p: seen.append(p.delay_ns))
    assert est.n == 3 and est.delay_ns == 200 and len(left) == 5  # the 200 ns probe ended it
    assert seen == [900, 700, 200]


def test_probe_burst_takes_at_least_two_probes_and_all_without_a_bound():
    exchange, clock, left = _scripted([100, 900, 50])
    assert probe_burst(exchange, clock, count=3, enough_ns=10_000).n == 2  # quick at once: still two
    exchange, clock, left = _scripted([900, 700, 200, 800, 100, 600, 500, 400])
    est = probe_burst(exchange, clock, count=8)
    assert est.n == 8 and est.delay_ns == 100 and not left
    exchange, clock, left = _scripted([900, 700, 800])
    assert probe_burst(exchange, clock, count=3, enough_ns=10).n == 3  # never quick enough: the whole burst


def _records(t, offsets, err=100_000):
    return [ClockRecord("offset", int(a), offset_ns=int(b), error_ns=err) for a, b in zip(t, offsets)]


def test_fit_recovers_offset_and_drift_and_rejects_outliers():
    t = np.arange(0, 600e9, 5e9).astype(np.int64) + 1_700_000_000 * 10**9
    true = -250e6 - 50e-6 * (t - t[0])
    rng = np.random.default_rng(1)
    noisy = true + rng.normal(0, 50e3, len(t))
    noisy[[7, 40, 90]] += 40e6  # three probes hit by a network stall
    fit = fit_clock(_records(t, noisy))
    pred = fit.offset_at(t)
    assert np.max(np.abs(pred - true)) < 100e3
    assert fit.drift_ppm == pytest.approx(-50.0, abs=0.5)
    assert fit.n_rejected >= 3


def test_single_record_gives_constant_offset_and_none_raises():
    fit = fit_clock(_records([5], [123]))
    assert fit.drift == 0 and fit.offset_ns == 123
    with pytest.raises(AlignmentError, match="no clock offset records"):
        fit_clock([ClockRecord("ntp", 1)])


def test_align_recording_maps_every_stream():
    header = Header(device="cyberglove", streams=["cyberglove/joints"])
    t = np.arange(10, dtype=np.int64) * 10**9
    vals = np.ones((10, 22), np.uint8)
    rec = Recording("x.xml", "xml", header, clock=_records([0, 9 * 10**9], [1000, 1000 + 9000]),
                    streams={"cyberglove/joints": StreamData("cyberglove/joints", t, np.arange(10), vals)})
    out = align_recording(rec)
    assert np.array_equal(out.streams["cyberglove/joints"].t_ns, t + 1000 + np.arange(10) * 1000)
    assert rec.streams["cyberglove/joints"].t_ns[1] == 10**9  # the original is untouched
    bare = Recording("y.xml", "xml", header, streams=rec.streams)
    with pytest.raises(AlignmentError, match="y.xml: no clock offset records"):
        align_recording(bare)
    kept = align_recording(bare, missing="keep")
    assert kept.problems and kept.clock_fit is None
