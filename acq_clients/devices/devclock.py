"""Device time to host time: an online fit of the lower envelope of read delays.

A device with a clock of its own (a sample counter at its crystal's pace, a
frame count) says *when* each sample was taken, in its time ``d``; the host
only knows when it *read* the sample, ``r``. ``r - d`` is the device clock's
offset to the host clock plus the transport delay, and the delay is never
negative: its smallest values (reads that came promptly) trace a straight line
``offset(d) = a + b (d - d_ref)`` — offset and drift — while scheduling stalls
of the host only ever lift points above it. :class:`DeviceClock` fits that
lower envelope online and maps each sample to ``d + offset(d)``.

The estimator (docs/time.md): each read gives one point, its newest sample (the
others waited behind it); points are binned by read time (``BIN_NS``) and each
bin keeps its lowest ``r - d``. Over the last ``WINDOW_NS`` of bins the
drift ``b`` is the slope through the lowest minima of the window's first and
last thirds (:func:`envelope_slope`; the lower hull's edge where a step of the
delay makes them disagree), which late reads never move; the line is then
lowered until it touches the lowest bin minimum (``a``), so it never passes
above a read that happened. The model restarts at a counter reset
or replacement (device time going backwards, or jumping a second or more ahead
of the host's) and after a step of the delay that lasts
``LATE_RESTART_NS`` (a new link or a device that restarted its counter); the
drift is kept across restarts (it belongs to the crystal). No fit is taken
whose drift is no crystal's (``MAX_DRIFT``): late reads only make a device look
slower, so a link falling behind looks like one, and the driver's rate is
trusted over it; a device clearly *faster* than its period says is followed at
once (``QUICK_SLOPE``). The error bound
is the median height of the bin minima above the line: how far a typical
bin's promptest read lies above the envelope, so how much a sample's instant
would move if the envelope's lowest point were that late.
"""

from __future__ import annotations

import time
from bisect import bisect_left, insort
from collections import OrderedDict, deque
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np

from formats.meta import ClockRecord

BIN_NS = 100_000_000  # one envelope point per 0.1 s of host time (the promptest read in it)
WINDOW_NS = 10_000_000_000  # the fit's window of host time
MIN_SPAN_NS = 1_000_000_000  # below this span of bins the drift is not fitted (the last one is kept) ...
QUICK_SPAN_NS = 200_000_000  # ... unless over this span it is clearly no crystal's drift but another
QUICK_SLOPE = 0.25  # period: a device running at another rate than configured (a replay at speed 10)
STEP_SLOPE = 0.02  # the thirds' and the hull's slopes differing by this fraction of the slope ...
STEP_SLOPE_MIN = 500e-6  # ... or at least this much (500 ppm, beyond any crystal): the delay stepped
# No crystal (nor a disciplined host clock) is this far off: a fit that says so has been tilted by
# reads that came late throughout a part of its window (a link that cannot keep up with its device,
# a host that starved its reader for a second, the first reads after a start), and the drift in
# force is kept. Only a device counting clearly faster than told is followed at once (QUICK_SLOPE),
# and then drifts from that rate, while the newer half of the window heads there too (a reader
# catching up with a backlog fakes a faster rate, but only until it has caught up).
MAX_DRIFT = 1e-3
AHEAD_RESTART_NS = 1_000_000_000  # a sample this much before the envelope: the counter jumped (reset, new device) ...
TREND_SPAN_NS = 50_000_000  # ... unless the envelope, over this much host time, already leads there (another rate)
LATE_RESTART_NS = 1_000_000_000  # every read this much above the envelope ...
LATE_PERSIST_NS = 2_000_000_000  # ... for this long (host time): the link's delay changed for good ...
LATE_GROWTH_NS = 500_000_000  # ... unless it grew by this much meanwhile: a link falling behind its device
# Once the window spans MIN_SPAN_NS the drift is fitted again every this many bins (a second),
# not at every bin: a crystal's drift does not move within a second, and the fit is most of
# what a sample costs a slow device's client (the offset and the bound follow every bin).
DRIFT_EVERY_BINS = 10
SHOWN_BY = 3.0  # a new drift is taken when the envelope shows it by three times the fit's bound


@dataclass(frozen=True)
class DeviceClockFit:
    """The mapping in force: ``t = d + offset_ns + drift * (d - d_ref_ns)``, within ``bound_ns``."""

    d_ref_ns: int
    offset_ns: int
    drift_ppm: float
    bound_ns: int
    points: int  # envelope points (bins) behind it
    restarts: int  # model restarts so far (0: the first model)
    reason: str  # why the model last (re)started

    def map(self, d_ns: np.ndarray) -> np.ndarray:
        d = np.asarray(d_ns, dtype=np.int64)
        rel = (d - self.d_ref_ns).astype(np.float64)
        return d + self.offset_ns + np.rint(rel * self.drift_ppm * 1e-6).astype(np.int64)


class DeviceClock:
    """Online mapping of one device's time to the host clock (see the module docstring)."""

    def __init__(self) -> None:
        self.drift = 0.0  # host seconds per device second, minus one
        self._rate = 0.0  # the device's rate against its period, as drift (0, or a faster rate followed)
        self._crystal = 0.0  # the drift in force before a faster rate was followed (restored if it is not confirmed)
        self.restarts = -1
        self._fit: DeviceClockFit | None = None  # made when asked for (:attr:`fit`), not at every point
        self._y0 = 0  # integer base of the offsets (floats near 1e18 would lose nanoseconds)
        self.restart("start")

    def restart(self, reason: str) -> None:
        """Forget the envelope (an outage, a counter reset); the drift is kept."""
        self._bins: OrderedDict[int, tuple[int, int]] = OrderedDict()  # bin -> (d, y) of its lowest y
        self._xs: deque[float] = deque()  # the bins' points as the fit takes them: d - d_ref ...
        self._ys: deque[float] = deque()  # ... and y, as floats, in the bins' order
        # Each bin's height y - drift * x under the drift _zb, in the bins' order and sorted: the
        # offset is their least, the bound their median (None: to be computed anew)
        self._zs: deque[float] = deque()
        self._sorted: list[float] = []
        self._zb: float | None = None
        self._ref = 0
        self._a = 0.0  # offset at d_ref, relative to _y0
        self._last_d: int | None = None
        self._last_t: int | None = None
        self._late_since: int | None = None
        self._late_excess = 0.0
        self._bound = 0
        self._first = (0, 0)  # the model's first point (d, y)
        self._quick = False  # the drift in force was taken from under MIN_SPAN_NS: no crystal's, follow the fit
        self._drift_bin: int | None = None  # the bin of the last fit over a window of MIN_SPAN_NS or more
        self.restarts += 1
        self._reason = reason
        self._fit = None

    @property
    def fit(self) -> DeviceClockFit | None:
        """The mapping in force (None before the model's first point)."""
        if self._fit is None and self._bins:
            self._fit = DeviceClockFit(self._ref, self._y0 + int(round(self._a)), self.drift * 1e6, self._bound,
                                       len(self._bins), self.restarts, self._reason)
        return self._fit

    @property
    def span_ns(self) -> int:
        """Host time the envelope spans since the model (re)started."""
        if not self._bins:
            return 0
        first, last = next(iter(self._bins.values())), next(reversed(self._bins.values()))
        return (last[0] + last[1]) - (first[0] + first[1])

    def remap(self, d_ns: np.ndarray) -> np.ndarray:
        """Host times of device times ``d_ns`` under the model as it is now (no new points):
        samples held back at a (re)start get the fit of what followed them."""
        t = self._apply(np.asarray(d_ns, dtype=np.int64))
        if len(t):
            self._last_t = max(self._last_t or 0, int(t.max()))
        return t

    def map(self, d_ns: np.ndarray, read_ns: int) -> np.ndarray:
        """Host times of samples with device times ``d_ns`` (int64, increasing), read together at ``read_ns``."""
        d = np.asarray(d_ns, dtype=np.int64)
        if len(d) == 1:
            return np.array([self.map_one(int(d[0]), read_ns)], dtype=np.int64)
        return self._map_block(d, read_ns) if len(d) else d

    def _map_block(self, d: np.ndarray, read_ns: int) -> np.ndarray:
        y = read_ns - d
        if not self._bins:
            self._y0 = int(y.min())
        y = y - self._y0
        j = int(np.argmin(y))
        self._check_restart(int(d[0]), int(d[j]), int(y[j]), read_ns)
        self._add(int(d[j]), int(y[j]), read_ns)
        t = self._apply(d)
        t = np.minimum(t, read_ns)  # a sample is never taken after it was read
        if self._last_t is not None and t[0] <= self._last_t:  # times only increase
            t = np.maximum(t, self._last_t + 1 + np.arange(len(t)))
        self._last_t, self._last_d = int(t[-1]), int(d[-1])
        return t

    def map_one(self, d: int, read_ns: int) -> int:
        """:meth:`map` of a read that brought one sample (a slow device's every read), in plain
        Python: the same numbers, without the cost of numpy calls on one element."""
        if not self._bins:
            self._y0 = read_ns - d
        y = read_ns - d - self._y0
        self._check_restart(d, d, y, read_ns)
        self._add(d, y, read_ns)
        t = min(d + self._y0 + round(self._a + self.drift * float(d - self._ref)), read_ns)
        if self._last_t is not None and t <= self._last_t:
            t = self._last_t + 1
        self._last_t, self._last_d = t, d
        return t

    # -- the model ------------------------------------------------------------------
    def _offset(self, d: int) -> float:
        return self._a + self.drift * (d - self._ref)

    def _apply(self, d: np.ndarray) -> np.ndarray:
        rel = (d - self._ref).astype(np.float64)
        return d + self._y0 + np.rint(self._a + self.drift * rel).astype(np.int64)

    def _check_restart(self, d_first: int, d_low: int, y_low: int, read_ns: int) -> None:
        if not self._bins:
            return
        if self._last_d is not None and d_first <= self._last_d:
            return self.restart("device time went back (counter reset)")
        excess = y_low - self._offset(d_low)
        if excess < -AHEAD_RESTART_NS and not self._on_trend(d_low, y_low):
            return self.restart("device time jumped ahead (counter reset or another device)")
        if excess <= LATE_RESTART_NS:
            self._late_since = None
        elif self._late_since is None:
            self._late_since, self._late_excess = read_ns, excess
        elif excess - self._late_excess > LATE_GROWTH_NS:
            self._late_since, self._late_excess = read_ns, excess  # ever later: a backlog, not a new delay
        elif read_ns - self._late_since > LATE_PERSIST_NS:
            self.restart("read delay stepped up for good (new link)")

    def _on_trend(self, d: int, y: int) -> bool:
        """Whether a point far ahead of the model lies where the envelope itself has been heading: a
        device counting at another rate than its period says (a replay at ``--speed 10``) leads its
        model ever more until the drift is fitted, and a read after a stall finds it far ahead; a
        counter that jumped leaves the envelope's line instead."""
        (d0, y0), (d1, y1) = self._first, next(reversed(self._bins.values()))
        if (d1 + y1) - (d0 + y0) < TREND_SPAN_NS or d1 <= d0:
            return False
        return y - (y0 + (y1 - y0) / (d1 - d0) * (d - d0)) >= -AHEAD_RESTART_NS

    def _add(self, d: int, y: int, read_ns: int) -> None:
        """One envelope point per read: its newest sample (those before it waited behind it)."""
        if not self._bins:
            self._ref = d
            self._a = float(y)
            self._first = (d, y)
        b = read_ns // BIN_NS
        old = self._bins.get(b)
        if old is None:
            self._bins[b] = (d, y)
            self._xs.append(float(d) - float(self._ref))
            self._ys.append(float(y))
            self._refit(b)
        elif y < old[1]:
            self._bins[b] = (d, y)
            self._set_point(b, d, y)
        self._a = min(self._a, y - self.drift * (d - self._ref))  # never above a read
        self._fit = None

    def _set_point(self, b: int, d: int, y: int) -> None:
        if next(reversed(self._bins)) == b:  # the newest bin (a bin read again after a clock step: rebuilt)
            x = self._xs[-1] = float(d) - float(self._ref)
            yf = self._ys[-1] = float(y)
            if self._zb is not None and len(self._zs) == len(self._xs):
                self._drop_z(self._zs.pop())
                self._put_z(yf - self._zb * x)
        else:
            self._xs = deque(float(d) - float(self._ref) for d, _ in self._bins.values())
            self._ys = deque(float(y) for _, y in self._bins.values())
            self._zb = None

    def _put_z(self, z: float) -> None:
        self._zs.append(z)
        insort(self._sorted, z)

    def _drop_z(self, z: float) -> None:
        del self._sorted[bisect_left(self._sorted, z)]

    def _heights(self) -> list[float]:
        """The window's bin heights under the drift in force, sorted: kept from bin to bin (an
        insertion and a removal), computed anew only when the drift moved."""
        b, x, y = self.drift, self._xs, self._ys
        if b != self._zb:
            self._zs = deque(yi - b * xi for xi, yi in zip(x, y))
            self._sorted = sorted(self._zs)
            self._zb = b
        elif len(self._zs) < len(x):  # the newest bin's
            self._put_z(y[-1] - b * x[-1])
        return self._sorted

    def _refit(self, newest: int) -> None:
        # In plain Python over the window's hundred-odd points, kept as floats from bin to bin:
        # numpy's per-call cost on so few points (an array built anew at every bin) outweighs its
        # speed; the drift's fit, due once a second, takes arrays. The offset and the bound come
        # from the bins' heights kept sorted (:meth:`_heights`), not a minimum and a median over
        # them at every bin (docs/results/bench_coordinator.md).
        while self._bins and next(iter(self._bins)) <= newest - WINDOW_NS // BIN_NS:
            self._bins.popitem(last=False)
            self._xs.popleft()
            self._ys.popleft()
            if self._zb is not None and len(self._zs) >= len(self._xs):  # its oldest bin too
                self._drop_z(self._zs.popleft())
        x, y = self._xs, self._ys
        span = (x[-1] + y[-1]) - (x[0] + y[0])  # host time (bins are read-time intervals)
        due = span < MIN_SPAN_NS or self._quick or self._rate != 0.0 or self._drift_bin is None \
            or newest - self._drift_bin >= DRIFT_EVERY_BINS
        if span >= QUICK_SPAN_NS and len(x) >= 3 and due:
            if span >= MIN_SPAN_NS:
                self._drift_bin = newest
            xa, ya = np.array(x), np.array(y)
            slope = envelope_slope(xa, ya, self.drift)
            half = len(xa) // 2
            recent = support_slope(xa[half:], ya[half:], slope)  # where the envelope heads now
            if self._rate != 0.0 and recent - self._rate > QUICK_SLOPE / 2:
                # Not a faster device: a reader held back at the stream's start, catching up, lowers
                # the delays as one would, until it has caught up. The rate in force before it.
                self.drift, self._rate, self._quick = self._crystal, 0.0, False
            elif self._quick or (span < MIN_SPAN_NS and slope - self.drift < -QUICK_SLOPE
                                 and recent - self.drift < -QUICK_SLOPE):
                if self._rate == 0.0:
                    self._crystal = self.drift
                self._quick = span < MIN_SPAN_NS
                self.drift = self._rate = slope
            elif span >= MIN_SPAN_NS and abs(slope - self._rate) <= MAX_DRIFT \
                    and drift_is_shown(xa, ya, slope, self.drift):
                self.drift = slope
        z = self._heights()
        a = self._a = z[0]
        self._bound = int(_middle(z) - a)


def _middle(s: list[float]) -> float:
    """The median of sorted numbers (``np.median``'s, to the bit)."""
    m = len(s) // 2
    return float(s[m]) if len(s) % 2 else (float(s[m - 1]) + float(s[m])) / 2


def hull_slope(x: np.ndarray, y: np.ndarray) -> float:
    """Slope of the edge of the points' lower convex hull above their mean ``x``: the line below
    every point closest to them on the whole (Moon, Skelly and Towsley's clock-skew estimator)."""
    xm = float(np.mean(x))
    # The same doubles as Python floats: indexing numpy arrays one element at a time is slow,
    # and every client refits 10 times a second whatever its device's rate.
    x, y = np.asarray(x, dtype=np.float64).tolist(), np.asarray(y, dtype=np.float64).tolist()
    hull: list[int] = []
    for i in range(len(x)):
        while len(hull) >= 2:
            a, b = hull[-2], hull[-1]
            if (y[b] - y[a]) * (x[i] - x[a]) >= (y[i] - y[a]) * (x[b] - x[a]):
                hull.pop()  # b lies on or above the segment a-i
            else:
                break
        hull.append(i)
    if len(hull) < 2:
        return 0.0
    for a, b in zip(hull, hull[1:]):
        if x[b] >= xm:
            return float((y[b] - y[a]) / (x[b] - x[a]))
    return float((y[hull[-1]] - y[hull[-2]]) / (x[hull[-1]] - x[hull[-2]]))


def drift_is_shown(x: np.ndarray, y: np.ndarray, slope: float, drift: float) -> bool:
    """Whether the window's envelope tells ``slope`` from the ``drift`` in force: the offsets
    the two drifts give two thirds of the window apart must differ by ``SHOWN_BY`` times what
    the floor is unsure of at its two ends. How unsure: the rise from each third's lowest bin
    to its third lowest (the lowest of a few delays lies above the true floor by about the
    gaps between the lowest ones). Microseconds when many reads come promptly, however late
    the rest; a millisecond when a loaded host lets only a few reads a third through
    promptly, and a drift fitted through the lowest of such reads is their noise
    (docs/time.md).
    """
    n = len(x)
    third = n // 3
    if third < 3:
        return True
    r = y - slope * x
    first, last = np.partition(r[:third], 2)[:3], np.partition(r[n - third:], 2)[:3]
    unsure = (first.max() - first.min()) + (last.max() - last.min())
    return abs(slope - drift) * (x[-1] - x[0]) * 2 / 3 > SHOWN_BY * unsure


def envelope_slope(x: np.ndarray, y: np.ndarray, guess: float = 0.0) -> float:
    """The drift: the thirds' slope (:func:`support_slope`, precise), unless it disagrees with
    the hull's (:func:`hull_slope`, which a step of the delay in the window's last third
    cannot tilt) by more than ``STEP_SLOPE`` of it or ``STEP_SLOPE_MIN``: then the hull's.
    (A late third whose every read came late, say the host starved the reader for a second
    early in a run, lifts the thirds' line by its delay over a third of the window.)"""
    hull = hull_slope(x, y)
    thirds = support_slope(x, y, hull)
    return thirds if abs(thirds - hull) <= max(STEP_SLOPE * abs(hull), STEP_SLOPE_MIN) else hull


def support_slope(x: np.ndarray, y: np.ndarray, guess: float = 0.0) -> float:
    """Slope of the lower envelope of the points ``(x, y)``: the line through the lowest point
    of the window's first third and that of its last third (lowest once the slope found so far
    is taken out; three rounds). Points lifted by late reads never move it, and its two points
    lie a third of the window or more apart, so the noise of the promptest reads hardly tilts
    it (the hull edge above the mean, the linear-programming answer, can be a single bin long).
    """
    n = len(x)
    if n < 6:
        return float((y[-1] - y[0]) / (x[-1] - x[0])) if n >= 2 and x[-1] > x[0] else guess
    third = n // 3
    b = guess
    for _ in range(3):
        r = y - b * x
        i = int(np.argmin(r[:third]))
        j = n - third + int(np.argmin(r[n - third:]))
        b = float((y[j] - y[i]) / (x[j] - x[i]))
    return b


# A device counts at most this much faster than its period says (500 ppm: ten times a common
# crystal's tolerance), and has one sample ready at the instant it is told to start (a timer
# that fires at once).
GATE_DRIFT = 500e-6
GATE_START_RECORDS = 1
GATE_EARLY = 0.5
# A frame counter (framed devices: checksummed, so no line noise) may lead the host's count of
# the device's periods by this much: a recording replayed at its own jittery timing does.
COUNTER_SLACK_NS = 50_000_000


def _raw_ns() -> int:
    """The host's unslewed clock: an NTP slew of the system clocks (seen: 5000 ppm) is no device's drift."""
    return time.clock_gettime_ns(time.CLOCK_MONOTONIC_RAW)


class ArrivalGate:
    """How many records a streaming device can have sent by now: its clock's bound on arrivals.

    A device that samples every ``period_ns`` (``scale`` times as fast when replayed at a speed)
    and was told to start at :meth:`start` has sent at most ``elapsed / period + 1`` records
    (``GATE_DRIFT`` allowed on its crystal) by the time they are read. Records beyond that bound
    arrived far earlier than the device's clock allows, so they are no samples of it (garbage on
    the line that happened to look like records). Host time here is the raw monotonic clock, so
    neither a step nor a slew of the system clock moves anything (``clock``: that clock, in ns).
    A period of 0 (a polled device) admits everything.
    """

    def __init__(self, clock: Callable[[], int] = _raw_ns) -> None:
        self.clock = clock
        self.period_ns = 0
        self.scale = 1.0
        self._t0: int | None = None
        self._n = 0

    def start(self, period_ns: int, scale: float = 1.0, now_ns: int | None = None) -> None:
        """The device was told to start now (call before the start command is sent)."""
        self.period_ns, self.scale = int(period_ns), float(scale)
        self._t0 = self.clock() if now_ns is None else now_ns
        self._n = 0

    def bound(self, now_ns: int | None = None, slack_ns: int = 0) -> int:
        """Records the device can have sent by ``now_ns`` (``clock``; default: now) since the
        start, ``slack_ns`` more allowed."""
        if self._t0 is None or self.period_ns <= 0:
            return 1 << 62
        now = self.clock() if now_ns is None else now_ns
        elapsed = (max(0, now - self._t0) + slack_ns) * self.scale * (1.0 + GATE_DRIFT)
        return int(elapsed // self.period_ns) + GATE_START_RECORDS

    def admit(self, k: int, now_ns: int | None = None) -> int:
        """How many of ``k`` records read now are within the bound (the newest of them are kept).

        A record may come up to ``GATE_EARLY`` of a period before its slot: a device whose
        samples are not evenly spaced (a replayed recording's jitter) sends no more records for
        it, and the bound still admits at most one more than the clock allows."""
        m = max(0, min(k, self.bound(now_ns, int(self.period_ns * GATE_EARLY / self.scale)) - self._n))
        self._n += m
        return m


def device_clock_record(device: str, fit: DeviceClockFit, t_ns: int) -> ClockRecord:
    """A file's record of the device-clock fit in force at client time ``t_ns``."""
    return ClockRecord(kind="device", t_ns=int(t_ns), offset_ns=fit.offset_ns, error_ns=fit.bound_ns,
                       fields={"device": device, "d_ref_ns": fit.d_ref_ns, "drift_ppm": round(fit.drift_ppm, 4),
                               "points": fit.points, "restarts": fit.restarts, "reason": fit.reason})
