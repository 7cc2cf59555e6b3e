"""NTP-style clock offset estimation between a client and the coordinator.

One probe is four timestamps: ``t1`` client send, ``t2`` coordinator receive,
``t3`` coordinator send, ``t4`` client receive (client times from the client
clock, coordinator times from the coordinator clock). For each probe

    offset = ((t2 - t1) + (t3 - t4)) / 2      coordinator clock minus client clock
    delay  = (t4 - t1) - (t3 - t2)             round trip spent on the network

Over a burst the probe with the smallest delay is the least disturbed by
queueing, so it is kept (min-delay filter). Whatever the path asymmetry, the
true offset lies within ``delay / 2`` of that probe's estimate: that is the
error bound reported.

Sign convention used everywhere in the project: ``offset_ns`` is what to add
to a client timestamp to get coordinator time.
"""

from __future__ import annotations

from collections.abc import Callable, Iterable
from dataclasses import dataclass

from acq_common.errors import ClockSyncError


@dataclass(frozen=True)
class Probe:
    t1: int
    t2: int
    t3: int
    t4: int

    @property
    def offset_ns(self) -> float:
        return ((self.t2 - self.t1) + (self.t3 - self.t4)) / 2

    @property
    def delay_ns(self) -> int:
        return (self.t4 - self.t1) - (self.t3 - self.t2)


@dataclass(frozen=True)
class OffsetEstimate:
    """Best offset of a burst: coordinator minus client clock, with its error bound."""

    offset_ns: int
    delay_ns: int
    error_ns: int
    n: int
    t_ns: int  # client time of the chosen probe's midpoint

    def to_coordinator(self, client_t_ns: int) -> int:
        return client_t_ns + self.offset_ns

    def to_client(self, coordinator_t_ns: int) -> int:
        return coordinator_t_ns - self.offset_ns


MIN_PROBES = 2  # a burst that may end early has at least this many probes


def _usable(p: Probe) -> bool:
    return p.delay_ns >= 0 and p.t4 >= p.t1


def estimate(probes: Iterable[Probe]) -> OffsetEstimate:
    """Min-delay estimate over a burst of probes.

    Probes with negative delay (impossible unless a clock stepped during the
    probe) are discarded. Raises :class:`ClockSyncError` when none is left.
    """
    good = [p for p in probes if _usable(p)]
    if not good:
        raise ClockSyncError("no usable clock probe (all lost or inconsistent)")
    best = min(good, key=lambda p: p.delay_ns)
    return OffsetEstimate(
        offset_ns=int(round(best.offset_ns)),
        delay_ns=best.delay_ns,
        error_ns=(best.delay_ns + 1) // 2,
        n=len(good),
        t_ns=(best.t1 + best.t4) // 2,
    )


def probe_burst(
    exchange: Callable[[], tuple[int, int] | None],
    clock: Callable[[], int],
    *,
    count: int = 8,
    enough_ns: int | None = None,
    on_probe: Callable[[Probe], None] | None = None,
) -> OffsetEstimate:
    """Run up to ``count`` probes and estimate.

    ``exchange()`` performs one request to the coordinator's time service and
    returns its ``(t2, t3)``, or ``None`` when the probe was lost; ``clock`` is
    the client clock that stamps ``t1`` and ``t4``. With ``enough_ns`` the burst
    ends early, after at least :data:`MIN_PROBES`, once a probe's delay is that
    small: the min-delay filter would pick it, or one as good, from the rest.
    ``on_probe`` is given every usable probe.
    """
    probes: list[Probe] = []
    best = float("inf")
    for _ in range(count):
        t1 = clock()
        reply = exchange()
        t4 = clock()
        if reply is not None:
            probe = Probe(t1, reply[0], reply[1], t4)
            probes.append(probe)
            if _usable(probe):
                best = min(best, probe.delay_ns)
                if on_probe is not None:
                    on_probe(probe)
            if enough_ns is not None and len(probes) >= MIN_PROBES and best <= enough_ns:
                break
    return estimate(probes)


def skewed_clock(offset_ns: int = 0, drift_ppm: float = 0.0, base: Callable[[], int] | None = None) -> Callable[[], int]:
    """A clock that runs ``drift_ppm`` fast and ``offset_ns`` ahead of ``base``.

    All processes on one machine (and in its network namespaces) share the
    kernel clock, so a client with a badly disciplined clock is simulated in
    software with this.
    """
    import time

    base = base or time.time_ns
    t0 = base()
    scale = drift_ppm * 1e-6

    def clock() -> int:
        t = base()
        return t + offset_ns + int((t - t0) * scale)

    return clock

