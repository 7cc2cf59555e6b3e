"""The device-clock fit: lower envelope of read delays, drift, restarts, bound (docs/time.md)."""

import numpy as np
import pytest
from hypothesis import given
from hypothesis import strategies as st

from acq_clients.devices.devclock import DeviceClock, _middle, support_slope

T0 = 1_800_000_000_000_000_000
PERIOD = 1_000_000_000 // 240


def stream(n: int, drift_ppm: float, delays: np.ndarray, speed: float = 1.0):
    """True instants, device times and read batches of a device whose clock runs ``drift_ppm`` fast
    (and ``speed`` times as fast as ``PERIOD`` says: a replay); a read returns everything that has
    arrived (a record waits for the ones before it)."""
    d = np.arange(n, dtype=np.int64) * PERIOD
    true = T0 + np.rint(d / (1 + drift_ppm * 1e-6) / speed).astype(np.int64)
    arrived = np.maximum.accumulate(true + delays)
    batches, i = [], 0
    while i < n:
        j = int(np.searchsorted(arrived, arrived[i] + 1_000_000, "right"))  # a read every ms or so
        batches.append((i, j, int(arrived[j - 1])))
        i = j
    return true, d, batches


def mapped(clock: DeviceClock, d, batches) -> np.ndarray:
    return np.concatenate([clock.map(d[i:j], r) for i, j, r in batches])


def late_reads(n: int, rng, stall_every: int = 100) -> np.ndarray:
    """A minimum link latency, exponential scheduling delays, and stalls of up to 40 ms."""
    delays = 80_000 + rng.exponential(400_000, n).astype(np.int64)
    stalls = rng.random(n) < 1 / stall_every
    delays[stalls] += rng.integers(2_000_000, 40_000_000, int(stalls.sum()))
    return delays


@pytest.mark.parametrize("drift_ppm", [-80.0, 0.0, 80.0])
def test_late_reads_leave_the_instants_within_a_tenth_of_a_millisecond(drift_ppm):
    rng = np.random.default_rng(7)
    n = 240 * 30
    true, d, batches = stream(n, drift_ppm, late_reads(n, rng))
    clock = DeviceClock()
    err = mapped(clock, d, batches) - true
    read_err = np.concatenate([np.full(j - i, r) for i, j, r in batches]) - true
    settled = err[240 * 2:]  # after the drift is fitted
    spread = np.abs(settled - np.median(settled))
    assert np.percentile(spread, 99) < 100_000 and np.percentile(np.abs(read_err - np.median(read_err)), 99) > 2_000_000
    assert clock.fit.drift_ppm == pytest.approx(-drift_ppm, abs=5)  # host time per device time
    assert (settled >= 0).all()  # never before the true instant once the drift is known: delays are never negative
    assert np.all(np.diff(mapped(DeviceClock(), d, batches)) > 0)


def test_a_sample_is_never_stamped_after_it_was_read():
    rng = np.random.default_rng(3)
    true, d, batches = stream(2000, 50.0, late_reads(2000, rng, stall_every=20))
    clock = DeviceClock()
    for i, j, r in batches:
        assert (clock.map(d[i:j], r) <= r).all()


def test_a_counter_reset_restarts_the_model():
    clock = DeviceClock()
    d = np.arange(500, dtype=np.int64) * PERIOD
    for k in range(500):
        clock.map(d[k:k + 1], T0 + int(d[k]) + 100_000)
    assert clock.restarts == 0
    t = clock.map(np.array([0], dtype=np.int64), T0 + int(d[-1]) + PERIOD + 100_000)  # counter back to 0
    assert clock.restarts == 1 and "back" in clock.fit.reason
    assert t[0] == T0 + int(d[-1]) + PERIOD + 100_000  # a new model, from this read
    clock.map(np.array([10 * 10**9], dtype=np.int64), T0 + int(d[-1]) + 2 * PERIOD)  # 8 s ahead of the host
    assert clock.restarts == 2 and "ahead" in clock.fit.reason


def test_a_stall_does_not_restart_the_model_but_a_lasting_step_does():
    clock = DeviceClock()
    for k in range(240 * 3):
        clock.map(np.array([k * PERIOD]), T0 + k * PERIOD + 100_000)
    base = 240 * 3
    backlog = np.arange(base, base + 120, dtype=np.int64) * PERIOD  # 0.5 s stall, read at once
    clock.map(backlog, T0 + int(backlog[-1]) + 100_000)
    assert clock.restarts == 0
    k = base + 120
    while clock.restarts == 0 and k < base + 240 * 10:  # now every read 1.5 s late: a new link
        clock.map(np.array([k * PERIOD]), T0 + k * PERIOD + 1_500_000_000)
        k += 1
    assert clock.restarts == 1 and "stepped" in clock.fit.reason
    assert (k - base - 120) * PERIOD >= 2_000_000_000  # only after it lasted


def test_the_bound_says_how_tight_the_envelope_is():
    rng = np.random.default_rng(5)
    tight, loose = DeviceClock(), DeviceClock()
    n = 240 * 10
    for clock, scale in ((tight, 20_000), (loose, 2_000_000)):
        delays = 80_000 + rng.exponential(scale, n).astype(np.int64)
        _, d, batches = stream(n, 0.0, delays)
        mapped(clock, d, batches)
    assert 0 <= tight.fit.bound_ns < 50_000 < loose.fit.bound_ns


def test_support_slope_ignores_points_above_the_envelope():
    x = np.arange(50, dtype=np.float64) * 1e8
    y = 3e-5 * x
    y[::3] += 5e6  # a third of the points lifted by late reads
    assert support_slope(x, y) == pytest.approx(3e-5, rel=1e-9)


def test_a_device_faster_than_its_configured_period_is_followed_within_a_fifth_of_a_second():
    # a replay at speed 10 of a device whose rate setting cannot follow: counts come ten times
    # as fast as the driver's period says; that is no drift, and must not wait for 1 s of data
    rng = np.random.default_rng(11)
    n = 240 * 10  # 10 s of counts, one second of host time
    true, d, batches = stream(n, 0.0, late_reads(n, rng))
    clock = DeviceClock()
    fast = [(i, j, T0 + (r - T0) // 10) for i, j, r in batches]
    err = mapped(clock, d, fast) - (T0 + (true - T0) // 10)
    later = err[int(0.3 * 240 * 10):]  # after 0.3 s of host time
    assert clock.fit.drift_ppm == pytest.approx(-900_000, rel=0.01)
    assert np.percentile(np.abs(later - np.median(later)), 99) < 200_000


def test_a_stall_before_the_faster_rate_is_fitted_does_not_restart_the_model():
    # ten times as fast as its period says, and the reader stalled for 0.15 s at 0.08 s, before
    # the rate could be fitted: the read after it finds the counter 1.35 s ahead of the model,
    # on the envelope's own line (a counter that jumped would leave it)
    rng = np.random.default_rng(13)
    n = 240 * 10
    true, d, batches = stream(n, 0.0, late_reads(n, rng))
    fast = [(i, j, T0 + (r - T0) // 10) for i, j, r in batches]
    stalled = []
    for i, j, r in fast:
        if 80_000_000 <= r - T0 < 230_000_000:
            continue  # nothing read during the stall ...
        if stalled and stalled[-1][1] < i:  # ... the read after it takes the backlog
            stalled.append((stalled[-1][1], j, r))
        else:
            stalled.append((i, j, r))
    clock = DeviceClock()
    mapped(clock, d, stalled)
    assert clock.restarts == 0, clock.fit.reason
    assert clock.fit.drift_ppm == pytest.approx(-900_000, rel=0.01)


def test_a_faster_device_held_for_the_warm_up_is_stamped_with_the_fit_of_all_its_reads():
    # the driver holds a restarted model's samples until the envelope spans a second (or the
    # stream ends: a replay at speed 10 of a 10-s recording lasts one), then maps them all with
    # the fit as it is: a rate taken from the first 0.2 s must have been refined since
    rng = np.random.default_rng(17)
    n = 240 * 10
    true, d, batches = stream(n, 0.0, late_reads(n, rng), speed=10)  # the host's delays as they are
    clock = DeviceClock()
    mapped(clock, d, batches)
    err = clock.remap(d) - true
    assert np.percentile(np.abs(err - np.median(err)), 99) < 200_000  # (the rate of the first 0.2 s: 410 µs)


def test_a_link_that_falls_behind_is_no_slower_device():
    # on time for 1.5 s, then the link carries only 60 % of what the device sends (a busy host's
    # pty): every read after that comes later than the one before, for two seconds. A device
    # slower than its driver was told would look the same; the driver's rate is trusted, so the
    # instants stay where the device's counter puts them
    n = 240 * 4
    d = np.arange(n, dtype=np.int64) * PERIOD
    true = T0 + d
    lag = np.maximum(0, true - T0 - 1_500_000_000) * 0.4 / 0.6  # the backlog the link builds up
    arrived = true + 100_000 + lag.astype(np.int64)
    clock = DeviceClock()
    t = np.concatenate([clock.map(d[k:k + 1], int(arrived[k])) for k in range(n)])
    assert abs(clock.fit.drift_ppm) < 100
    assert np.abs(clock.remap(d) - true - 100_000).max() < 200_000
    assert np.abs(t - true)[: 240 * 2].max() < 200_000


def test_a_link_ever_further_behind_does_not_restart_the_model():
    # a pty that carries 60 % of what its device sends for 4 s: reads over a second late for
    # more than two seconds, but later and later (a backlog), not a new link's steady delay
    n = 240 * 6
    d = np.arange(n, dtype=np.int64) * PERIOD
    true = T0 + d
    lag = (np.maximum(0, true - T0 - 1_500_000_000) * 0.4 / 0.6).astype(np.int64)
    clock = DeviceClock()
    t = np.concatenate([clock.map(d[k:k + 1], int(true[k] + 100_000 + lag[k])) for k in range(n)])
    assert lag[-1] > 2_500_000_000 and clock.restarts == 0
    assert np.abs(t - true).max() < 200_000


def test_a_reader_starved_early_in_a_run_does_not_tilt_the_drift():
    # 1.5 s of prompt reads, then the host starves the reader for 1.2 s (every read 1-3 ms late,
    # over a third of the window so far): those reads lift the whole of the envelope's last
    # third, and the line through the thirds' lowest points followed them up to +749 ppm, inside
    # the 0.1 % no crystal is off by (a measured can run: +965 ppm, samples 1.3 ms late); the
    # hull's slope, which they do not tilt, differs from it by over 500 ppm and is taken
    rng = np.random.default_rng(5)
    n = 240 * 4
    delays = 80_000 + rng.exponential(30_000, n).astype(np.int64)
    delays[360:648] += rng.integers(1_000_000, 3_000_000, 288)
    true, d, batches = stream(n, 80.0, delays)
    clock = DeviceClock()
    drifts, errs = [], []
    for i, j, r in batches:
        errs.append(clock.map(d[i:j], r) - true[i:j])
        if j > 240 * 1.2:
            drifts.append(clock.fit.drift_ppm)
    err = np.concatenate(errs)[288:]  # after the first fit
    assert max(abs(x + 80.0) for x in drifts) < 50  # within what 1 s of prompt reads can tell
    assert np.abs(err - np.median(err)).max() < 100_000


@given(st.lists(st.floats(min_value=-1e12, max_value=1e12, allow_nan=False), min_size=1, max_size=120))
def test_the_fits_median_is_numpys_to_the_bit(values):
    v = np.array(values, dtype=np.float64)
    assert _middle(sorted(values)) == float(np.median(v))


@given(st.integers(0, 2**32 - 1))
def test_the_heights_kept_from_bin_to_bin_are_those_of_the_window(seed):
    """The bins' heights under the drift, kept sorted across new bins, bins read again, the
    window moving on, drift refits and restarts, are the window's; the offset is their least and
    the bound their median above it, as computed from scratch (to a nanosecond: the two roundings)."""
    rng = np.random.default_rng(seed)
    clock = DeviceClock()
    k, period, read = 0, 50_000_000, T0
    for _ in range(600):
        k += 1 if rng.random() < 0.97 else int(rng.integers(2, 400))  # a gap moves the window on
        d = k * period
        read = max(read, T0 + d) + int(rng.exponential(2_000_000))
        if rng.random() < 0.02:
            read -= int(rng.integers(0, 300_000_000))  # the host clock stepped back: a bin read again
        bins = len(clock._bins), next(reversed(clock._bins), None)
        clock.map_one(d, read)
        if clock._zb is None:  # rebuilt at the next bin
            continue
        b, x, y = clock._zb, clock._xs, clock._ys
        z = [yi - b * xi for xi, yi in zip(x, y)]
        assert list(clock._zs) == z and clock._sorted == sorted(z)
        if (len(clock._bins), next(reversed(clock._bins))) != bins and clock.drift == b:  # a new bin: refitted
            assert clock._a <= min(z)
            assert abs(clock._bound - int(float(np.median(np.array(z) - min(z))))) <= 1


@given(st.integers(0, 2**32 - 1))
def test_a_read_of_one_sample_is_mapped_as_a_block_of_one_would_be(seed):
    """``map_one`` (plain Python, a slow device's every read) against the numpy path, to the
    nanosecond: stalls, a host clock stepping back, counter resets and jumps, bursts."""
    rng = np.random.default_rng(seed)
    one, block = DeviceClock(), DeviceClock()
    k, period = 0, int(rng.choice([1_000_000, 8_333_333, 100_000_000]))
    for _ in range(400):
        if rng.random() < 0.01:
            k = max(0, k - int(rng.integers(1, 1000)))  # the counter reset
        elif rng.random() < 0.01:
            k += int(rng.integers(1, 1000))  # it jumped
        d = k * period
        k += 1
        read = T0 + d + int(rng.exponential(300_000)) + int(rng.random() < 0.05) * int(rng.integers(0, 300_000_000))
        assert one.map_one(d, read) == int(block._map_block(np.array([d], dtype=np.int64), read)[0])
        assert one.fit == block.fit


def test_a_reader_held_back_at_the_start_and_catching_up_is_no_faster_device():
    """A busy host reads a new 10 Hz stream 350 ms late at first, then ever less late, prompt after
    0.8 s: the delays fall as a faster device's would, but only until the reader has caught up.
    Taken for a device 34 % fast, the stamps ran ever earlier (3 s off after 10 s)."""
    period = 100_000_000
    n = 100
    true = T0 + np.arange(n, dtype=np.int64) * period
    arrived = np.maximum.accumulate(true + np.maximum(1_000_000, 350_000_000 - np.arange(n) * 45_000_000))
    clock, t, i = DeviceClock(), [], 0
    d = np.arange(n, dtype=np.int64) * period
    while i < n:
        j = int(np.searchsorted(arrived, arrived[i], "right"))  # what has arrived, read at once
        t.extend(clock.map(d[i:j], int(arrived[j - 1])).tolist())
        i = j
        if i == 12:  # 1.2 s in: what the warm-up hold re-stamps its first samples with
            early = clock.remap(d[:9]) - true[:9]
    err = np.array(t) - true
    assert np.abs(err[10:]).max() <= 1_000_000  # the reads' least delay: the envelope
    assert np.abs(early).max() <= 1_000_000
    assert abs(clock.fit.drift_ppm) < 100


@pytest.mark.parametrize("seed", range(100))
def test_a_slow_device_on_a_loaded_host_takes_no_drift_its_reads_cannot_show(seed):
    # A 30 Hz camera read frame by frame on a loaded host: each frame 0.15 ms after its instant
    # at best, most a millisecond or more later, so a third of a 1-2 s window holds only a few
    # prompt reads, and the line through two thirds' lowest took their noise for a drift
    # (hundreds of ppm: stamps a millisecond off within seconds, measured on a loaded machine)
    rng = np.random.default_rng(seed)
    period, n = 1_000_000_000 // 30, 30 * 6
    d = np.arange(n, dtype=np.int64) * period
    true = T0 + d
    delays = 150_000 + rng.exponential(3_000_000, n).astype(np.int64)
    clock = DeviceClock()
    t, drifts = [], []
    for k in range(n):
        t.append(clock.map_one(int(d[k]), int(true[k] + delays[k])))
        drifts.append(clock.drift * 1e6)
    err = np.array(t[30:]) - true[30:]  # after the first second (the warm-up re-stamps those)
    assert max(map(abs, drifts)) < 300 and np.abs(err).max() < 1_000_000, (max(map(abs, drifts)), np.abs(err).max())
