"""The simulated worlds of ``handle demo``: physical scenarios for the lab's simulators.

Scenario sources (:func:`scenario_sources`) are signal sources
(``block(stream, t_s)``) for the device simulators of :mod:`replay.lab`.
A simulator's ``t_s`` restarts with every run (the device streams only while
a run is prepared), but the simulated world does not: it runs on the host's
wall clock, so every device sees one consistent world and the ground truth of
any recorded sample follows from its timestamp alone (the clients run on the
same host; their clocks are its clock). The world is an endless sequence of
cycles, each built deterministically from ``(seed, cycle number)``:

- ``grasp``: every cycle of 7 s holds each of the seven simulated primitives
  for 1 s, in one order drawn from the seed, each grasp a little different
  every cycle (:class:`acq_synthetic.scenarios.GraspScenario` variations); it drives
  ``tekscan/pressure`` and a consistent ``cyberglove/joints``. A run of 8 s
  or more holds every primitive for a full second.
- ``softness``: the index fingertip presses a two-material object (soft for
  x < 24 cm, hard for x >= 24 cm, 8 x 4 cm) in 1-s slots, alternating sides
  (:class:`acq_synthetic.scenarios.SoftnessScenario` Hertz contact); it drives the
  pad of ``tekscan/pressure`` and station 1 of ``polhemus/pose``. Each press
  is labelled by where it was made, as on a reference object of known layout.
- ``explore``: the fingertip presses the cells of a board (wood with a
  silicone patch) where a live exploration's latest target says
  (:class:`acq_synthetic.touch_world.TouchWorld`; pass ``targets=``); it drives
  the pad and station 1, like ``softness``.

The models' side of the demo (:mod:`acq_models.demo`) labels recordings from
a world's parameters.
"""

from __future__ import annotations

import time
from dataclasses import dataclass
from typing import Any

import numpy as np

from acq_synthetic.scenarios import (
    REFERENCE_MATERIALS,
    TRACKER_STREAM,
    GraspScenario,
    Material,
    Press,
    SoftnessScenario,
)
from acq_synthetic.touch_world import TouchWorld
from formats.catalog import stream
from formats.regions import PRIMITIVES, RegionTable

SCENARIOS = ("grasp", "softness", "explore")
SCENARIO_DEVICES = {"grasp": ("tekscan", "cyberglove"), "softness": ("tekscan", "polhemus"),
                    "explore": ("tekscan", "polhemus")}


# Run length (s) for a convincing demo: every grasp held for a full second in
# each run; for softness, 2 runs give about 8 presses of each material; for explore,
# a run of 30 s makes 15 presses.
RECOMMENDED_RUN_S = {"grasp": 8.0, "softness": 8.0, "explore": 30.0}
GRASP_SEGMENT_S = 1.0
PRESS_SLOT_S = 1.0
PRESSES_PER_CYCLE = 8
OBJECT_X_CM = (20.0, 28.0)
OBJECT_Y_CM = (-2.0, 2.0)
OBJECT_SPLIT_X_CM = 24.0


# --- the simulated world --------------------------------------------------------------
class WorldClock:
    """Maps one simulator's device time ``t_s`` to world time (host wall clock, seconds).

    A simulator asks for a block when its first sample is due, or later when
    the host is busy, never earlier. So the offset world - device is the
    smallest ``now - t_s[0]`` seen since streaming started (it settles within
    the first blocks and no lateness moves it later). It is fixed anew when
    the device time goes back (streaming restarted for a new run) or when a
    block comes more than ``skip_s`` late (the simulator skipped ahead after
    a stall; the world went on meanwhile).
    """

    def __init__(self, skip_s: float = 1.0, now=time.time) -> None:
        self.skip_s = skip_s
        self._now = now
        self._offset: float | None = None
        self._last = float("-inf")

    def world(self, t_s: np.ndarray) -> np.ndarray:
        t = np.asarray(t_s, dtype=np.float64).reshape(-1)
        if not len(t):
            return t
        late = self._now() - t[0]
        if self._offset is None or t[0] < self._last or late - self._offset > self.skip_s:
            self._offset = late
        else:
            self._offset = min(self._offset, late)
        self._last = t[0]
        return self._offset + t


class CyclicWorld:
    """An endless sequence of cycles of ``period_s``; cycle ``c`` is the scenario ``build(c)``.

    ``block(name, t_world)`` and the truth functions take world times (wall
    clock seconds); every cycle is deterministic, so the world can be rebuilt
    from its parameters to label a recording afterwards.
    """

    period_s: float = 1.0

    def __init__(self) -> None:
        self._cache: dict[int, Any] = {}

    def build(self, cycle: int):
        raise NotImplementedError

    def cycle(self, c: int):
        if c not in self._cache:
            if len(self._cache) > 8:
                self._cache.clear()
            self._cache[c] = self.build(c)
        return self._cache[c]

    def _split(self, t_world: np.ndarray):
        t = np.asarray(t_world, dtype=np.float64).reshape(-1)
        c = np.floor(t / self.period_s).astype(np.int64)
        for k in np.unique(c):
            sel = c == k
            yield int(k), sel, t[sel] - k * self.period_s

    def block(self, name: str, t_world: np.ndarray) -> np.ndarray:
        t = np.asarray(t_world, dtype=np.float64).reshape(-1)
        spec = stream(name)
        out = np.zeros((len(t), *spec.shape), dtype=spec.dtype)
        for k, sel, local in self._split(t):
            out[sel] = self.cycle(k).block(name, local)
        return out


class GraspWorld(CyclicWorld):
    """Cycles of the seven primitives, each held ``segment_s``: the same order every
    cycle (drawn from the seed), each grasp a little different every time."""

    def __init__(self, *, seed: int = 0, segment_s: float = GRASP_SEGMENT_S, flip: float = 0.08) -> None:
        super().__init__()
        self.seed = seed
        self.segment_s = float(segment_s)
        self.flip = flip
        self.period_s = self.segment_s * len(PRIMITIVES)
        self.regions = RegionTable.load()
        # One order for every cycle, so any 7 consecutive segments hold every primitive.
        self.order = tuple(PRIMITIVES[i] for i in np.random.default_rng([seed, 0]).permutation(len(PRIMITIVES)))

    def build(self, c: int) -> GraspScenario:
        rng = np.random.default_rng([self.seed, 1, c & 0xFFFFFFFF])
        return GraspScenario([(p, self.segment_s) for p in self.order], seed=int(rng.integers(2**31)),
                             flip=self.flip, regions=self.regions)

    def labels_at(self, t_world: np.ndarray) -> list[str]:
        """The primitive held at each world time."""
        t = np.asarray(t_world, dtype=np.float64).reshape(-1)
        out = np.empty(len(t), dtype=object)
        for k, sel, local in self._split(t):
            out[sel] = self.cycle(k).labels_at(local)
        return list(out)

    def one_primitive(self, t0: np.ndarray, t1: np.ndarray) -> np.ndarray:
        """Whether ``[t0, t1)`` lies inside one held segment (no change of primitive)."""
        seg0 = np.floor(np.asarray(t0) / self.segment_s)
        seg1 = np.floor((np.asarray(t1) - 1e-9) / self.segment_s)
        return seg0 == seg1


@dataclass(frozen=True)
class TwoMaterialObject:
    """An 8 x 4 cm object: ``materials[0]`` for x < ``split_x``, ``materials[1]`` beyond."""

    materials: tuple[Material, Material] = (REFERENCE_MATERIALS[0], REFERENCE_MATERIALS[2])
    x_cm: tuple[float, float] = OBJECT_X_CM
    y_cm: tuple[float, float] = OBJECT_Y_CM
    split_x: float = OBJECT_SPLIT_X_CM

    def material_at(self, x: float, y: float) -> int:
        return int(x >= self.split_x)

    def name_at(self, x: float, y: float) -> str:
        return self.materials[self.material_at(x, y)].name


class SoftnessWorld(CyclicWorld):
    """Presses on a :class:`TwoMaterialObject` in ``slot_s`` slots, alternating its two sides.

    A press lasts 70-90 % of its slot (down and up, raised cosine), the rest
    is the glide to the next position. Positions keep 0.3 cm from the
    materials' border and from the object's edge.
    """

    def __init__(self, *, seed: int = 0, slot_s: float = PRESS_SLOT_S, presses_per_cycle: int = PRESSES_PER_CYCLE,
                 obj: TwoMaterialObject | None = None) -> None:
        super().__init__()
        self.seed = seed
        self.slot_s = float(slot_s)
        self.n = int(presses_per_cycle)
        self.obj = obj or TwoMaterialObject()
        self.period_s = self.slot_s * self.n

    def _position(self, rng, side: int) -> tuple[float, float]:
        lo, hi = (self.obj.x_cm[0], self.obj.split_x) if side == 0 else (self.obj.split_x, self.obj.x_cm[1])
        y0, y1 = self.obj.y_cm
        return float(rng.uniform(lo + 0.3, hi - 0.3)), float(rng.uniform(y0 + 0.3, y1 - 0.3))

    def build(self, c: int) -> SoftnessScenario:
        rng = np.random.default_rng([self.seed, 2, c & 0xFFFFFFFF])
        presses = []
        for j in range(self.n):
            side = (c * self.n + j) % 2  # strictly alternating across cycles too
            x, y = self._position(rng, side)
            m = self.obj.material_at(x, y)
            dur = self.slot_s * float(rng.uniform(0.7, 0.9))
            presses.append(Press(
                j * self.slot_s, dur, self.slot_s - dur, x, y, m,
                self.obj.materials[m].stiffness * float(rng.normal(1.0, 0.04)), float(rng.uniform(500.0, 900.0)),
                float(rng.normal(1.5, 0.05)), (float(rng.uniform(-0.12, 0.12)), float(rng.uniform(-0.12, 0.12))),
            ))
        return SoftnessScenario(presses, list(self.obj.materials), seed=int(rng.integers(2**31)))


class DeviceView:
    """What one device's simulator sees of a world: ``block(name, t_s)`` in its own device time.

    Tracker stations the world does not move hold still at fixed positions
    (a station without a sensor plugged in would not be reported at all).
    """

    def __init__(self, world: CyclicWorld | TouchWorld, clock: WorldClock | None = None) -> None:
        self.world = world
        self.clock = clock or WorldClock()

    def open(self) -> None:
        """Open what the world needs in the simulator's process (a world steered over the network)."""
        if hasattr(self.world, "open"):
            self.world.open()

    def close(self) -> None:
        if hasattr(self.world, "close"):
            self.world.close()

    def block(self, name: str, t_s: np.ndarray) -> np.ndarray:
        values = self.world.block(name, self.clock.world(t_s))
        if name == TRACKER_STREAM:
            values = _fill_stations(values)
        return values


def _fill_stations(pose: np.ndarray) -> np.ndarray:
    bad = ~np.isfinite(pose).all(axis=2)
    if np.any(bad):
        pose = pose.copy()
        station = np.nonzero(bad)[1]
        pose[bad] = np.column_stack([30.0 + 5.0 * station, np.full(len(station), 10.0), np.full(len(station), 20.0),
                                     np.ones(len(station)), np.zeros((len(station), 3))])
    return pose


def make_world(scenario: str, *, seed: int = 0, **params) -> CyclicWorld | TouchWorld:
    """The world of ``scenario`` ("grasp", "softness" or "explore"); ``params`` go to its constructor."""
    if scenario == "grasp":
        return GraspWorld(seed=seed, **params)
    if scenario == "softness":
        return SoftnessWorld(seed=seed, **params)
    if scenario == "explore":
        return TouchWorld(seed=seed, **params)
    raise ValueError(f"unknown scenario {scenario!r}; choose one of {', '.join(SCENARIOS)}")


DESCRIPTIONS = {
    "grasp": "the hand holds seven grasp primitives for 1 s each, in a 7-s cycle (tekscan pad, cyberglove flexion)",
    "softness": "the fingertip presses a soft|hard object once a second, alternating sides (tekscan pad, polhemus "
                "station 1)",
    "explore": "the fingertip presses a wood board with a silicone patch where the live exploration's next target "
               "says, once every 2 s (tekscan pad, polhemus station 1)",
}


def describe_scenario(scenario: str) -> str:
    """One line saying what ``scenario`` simulates and on which devices."""
    if scenario not in DESCRIPTIONS:
        raise ValueError(f"unknown scenario {scenario!r}; choose one of {', '.join(SCENARIOS)}")
    return DESCRIPTIONS[scenario]


def scenario_sources(scenario: str, *, seed: int = 0, **params) -> dict[str, DeviceView]:
    """Signal sources for the simulators of ``scenario``, keyed by device name.

    ``grasp``: ``tekscan`` and ``cyberglove``; ``softness`` and ``explore``:
    ``tekscan`` and ``polhemus``. Each device gets its own view (and its own copy of the
    world, so simulator threads share nothing). Pass them as
    ``LocalLab(sources=...)``; the simulators' nominal rates are fine.
    """
    if scenario not in SCENARIO_DEVICES:
        raise ValueError(f"unknown scenario {scenario!r}; choose one of {', '.join(SCENARIOS)}")
    return {dev: DeviceView(make_world(scenario, seed=seed, **params)) for dev in SCENARIO_DEVICES[scenario]}
