"""Simulated worlds that follow an experiment protocol, one run's condition at a time.

``handle demo --protocol FILE`` drives its simulators with a
:class:`ProtocolView` per device. Before each run the demo tells every view the
run's condition (:meth:`ProtocolView.control`), and the view rebuilds its world
for it, so what the devices record is what the protocol asked for:

- ``world = "hold"``: the hand holds the condition's grasp primitive (``P3``,
  ``Primitive_3``) for the whole run, a little different every second
  (:class:`acq_synthetic.scenarios.GraspScenario` variations);
- ``world = "press"``: the fingertip presses the condition's reference
  material (``soft``, ``medium``, ``hard``) once a second;
- ``world = "object"``: the fingertip presses an object made of two materials,
  ``materials[condition]`` (left of x = 24 cm, right of it), once a second,
  alternating sides (:class:`acq_synthetic.worlds.SoftnessWorld`).

A task's ``[task.simulation]`` table picks the world. The world runs on the
host's wall clock as the demo's scenario worlds do (:mod:`acq_synthetic.worlds`).
"""

from __future__ import annotations

import re
from typing import Any

import numpy as np

from acq_synthetic.scenarios import REFERENCE_MATERIALS, GraspScenario
from acq_synthetic.worlds import CyclicWorld, DeviceView, SoftnessWorld, TwoMaterialObject
from formats.regions import PRIMITIVES, RegionTable

WORLDS = ("hold", "press", "object")
WORLD_DEVICES = {"hold": ("tekscan", "cyberglove"), "press": ("tekscan", "polhemus"), "object": ("tekscan", "polhemus")}
_MATERIALS = {m.name: m for m in REFERENCE_MATERIALS}


class HoldWorld(CyclicWorld):
    """One grasp primitive held, in 1-s cycles that each vary the grasp a little."""

    def __init__(self, primitive: str, *, seed: int = 0, flip: float = 0.08) -> None:
        super().__init__()
        self.primitive = primitive_of_condition(primitive)
        self.seed = seed
        self.flip = flip
        self.period_s = 1.0
        self.regions = RegionTable.load()

    def build(self, c: int) -> GraspScenario:
        rng = np.random.default_rng([self.seed, 3, PRIMITIVES.index(self.primitive), c & 0xFFFFFFFF])
        return GraspScenario([(self.primitive, self.period_s)], seed=int(rng.integers(2**31)), flip=self.flip,
                             ramp_s=0.0, regions=self.regions)


def primitive_of_condition(condition: str) -> str:
    """``P3``, ``3`` or ``Primitive_3`` -> ``Primitive_3``; anything else is refused."""
    m = re.fullmatch(r"(?:[Pp](?:rimitive)?_?)?([1-7])", str(condition).strip())
    if not m:
        raise ValueError(f"condition {condition!r} names no grasp primitive (P1..P7)")
    return PRIMITIVES[int(m.group(1)) - 1]


def material(name: str):
    if name not in _MATERIALS:
        raise ValueError(f"condition {name!r} names no reference material ({', '.join(_MATERIALS)})")
    return _MATERIALS[name]


def make_condition_world(simulation: dict[str, Any], condition: str, *, seed: int = 0) -> CyclicWorld:
    """The world of one run: the task's ``simulation`` table and the run's condition."""
    kind = simulation.get("world")
    if kind == "hold":
        return HoldWorld(condition, seed=seed)
    if kind == "press":
        m = material(condition)
        return SoftnessWorld(seed=seed, obj=TwoMaterialObject(materials=(m, m)))
    if kind == "object":
        names = (simulation.get("materials") or {}).get(condition)
        if not isinstance(names, list) or len(names) != 2:
            raise ValueError(f"[task.simulation] materials gives no two materials for object {condition!r}")
        return SoftnessWorld(seed=seed, obj=TwoMaterialObject(materials=(material(names[0]), material(names[1]))))
    raise ValueError(f"[task.simulation] world must be one of {', '.join(WORLDS)}, not {kind!r}")


class ProtocolView(DeviceView):
    """A device's view of the protocol's world; :meth:`control` switches it to a run's condition.

    Until the first run it shows a hand at rest (primitive 7, no contact).
    """

    def __init__(self, seed: int = 0) -> None:
        super().__init__(HoldWorld("P7", seed=seed))
        self.seed = seed

    def control(self, msg: dict[str, Any]) -> None:
        """``{"simulation": {...}, "condition": "P3", "seed": 1}``: the world of the next run."""
        self.world = make_condition_world(msg.get("simulation") or {}, str(msg.get("condition")),
                                          seed=int(msg.get("seed", self.seed)))


def truth_of(simulation: dict[str, Any], condition: str) -> str:
    """The ground-truth label of a whole run of ``condition`` (the primitive or the material; an object's name)."""
    kind = simulation.get("world")
    if kind == "hold":
        return primitive_of_condition(condition)
    return condition
