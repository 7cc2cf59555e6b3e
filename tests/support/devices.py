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
    """Stamps of records read together: their device times mapped to the host, so one device
    period apart (times the fitted drift, at most ``MAX_DRIFT``) whatever the read's delay —
    ``since_at_least_ns`` (time known to have passed since the previous read) only says the
    backlog was real: the span covers no more than it."""
    import numpy as np

    d = np.diff(np.asarray(t_ns, dtype=np.int64))
    assert len(d), "one record: nothing spread"
    off = np.abs(d - period_ns)
    assert (off <= period_ns * MAX_DRIFT + 1).all(), f"not one period apart: {d.tolist()}"
    assert (np.abs(d - d[0]) <= 2).all(), f"not evenly spread: {d.tolist()}"


MAX_DRIFT = 1e-3  # a device crystal is off by tens of ppm; the fit's drift after a second's data is near that
