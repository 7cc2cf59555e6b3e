"""What the driver tests share: simulators and drivers made on demand and always released,
and reading a driver until enough frames came."""

from __future__ import annotations

import time
from collections.abc import Callable, Iterator
from typing import Any


def simulators(cls: type, **defaults: Any) -> Iterator[Callable[..., Any]]:
    """Body of a fixture: ``make(**options)`` opens and starts a ``cls`` simulator (on a new pty);
    every one made is stopped when the test ends, whatever its outcome."""
    made: list[Any] = []

    def make(**options: Any) -> Any:
        sim = cls.open(**{**defaults, **options})
        made.append(sim)
        return sim.start()

    try:
        yield make
    finally:
        for sim in made:
            sim.stop()


def drivers(cls: type, *, opened: bool = False) -> Iterator[Callable[..., Any]]:
    """Body of a fixture: ``make(**config)`` creates a ``cls`` driver (and opens it when
    ``opened``); every one made is closed when the test ends."""
    made: list[Any] = []

    def make(**config: Any) -> Any:
        dev = cls(**config)
        made.append(dev)
        if opened:
            dev.open()
        return dev

    try:
        yield make
    finally:
        for dev in made:
            dev.close()


def read_until(dev: Any, done: Callable[[list], bool], timeout: float = 10.0) -> list:
    """Frames read from ``dev`` until ``done(frames)`` or the timeout."""
    frames: list = []
    deadline = time.monotonic() + timeout
    while not done(frames) and time.monotonic() < deadline:
        frames += dev.read(0.1)
    return frames


def assert_spread_back(t_ns, period_ns: int, since_at_least_ns: int) -> None:
    """Stamps of records read together: evenly spread, at most one device period apart, and no
    closer than the time known to have passed since the previous read allows (they are kept
    inside it: ``min(period, since / n)`` apart, ``Device.spread_stamps``)."""
    import numpy as np

    d = np.diff(np.asarray(t_ns, dtype=np.int64))
    assert len(d) and (d == d[0]).all(), f"not evenly spread: {d.tolist()}"
    low = min(period_ns, since_at_least_ns // (len(d) + 1))
    assert low <= d[0] <= period_ns, f"{d[0] / 1e6:.3f} ms apart, outside [{low / 1e6:.3f}, {period_ns / 1e6:.3f}] ms"
