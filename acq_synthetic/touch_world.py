"""The world of ``handle demo --scenario explore``: a fingertip that presses where it is told.

A board of cells (an exploration layout file, default
``acq_synthetic/data/touch_layout.json``: wood with a silicone patch) lies under
the tracked index fingertip. The world presses in fixed slots of the host's
wall clock (slot j starts at j * ``period_s``): a press of ``press_s``
(Hertz contact as :class:`acq_synthetic.scenarios.SoftnessScenario` makes it,
with the stiffness of the cell's material), then a pause of ``gap_s``: the
finger stays lifted in place for ``hold_s``, then glides to the next position.

Where the next press goes comes from ``targets``: anything with
``received() -> [(press_end_ns, x_cm, y_cm), ...]`` (the targets a live
exploration published so far). Press j goes to the latest target whose
press ended before slot j - 1's glide began (``decide_s`` into the slot),
else where press j - 1 went (the first press of all: ``start``, by default
a cell of the task's material). The rule depends only on the targets'
contents, not on when a simulator asked, so the Tekscan and the Liberty
simulators (each with its own copy of the world, in its own process) agree
as long as a target arrives before the glide starts: about 0.5 s after the
release that produced it (the contact ends before the press's lift does).
A position, once decided, is kept.

The stiffnesses (:data:`STIFFNESS`) are stand-ins: a soft and a hard
material as the softness scenario's reference materials, named after the
layout's materials.
"""

from __future__ import annotations

import json
import math
from collections.abc import Sequence
from dataclasses import dataclass, replace
from importlib import resources

import numpy as np

from formats.catalog import stream

from .exploration_world import Layout, layout_from_dict, load_layout
from .scenarios import TRACKER_STREAM, Material, Press, SoftnessScenario

TOUCH_LAYOUT = "touch_layout.json"
# Stand-in stiffness k (c_P = k d^1.5, raw counts per cm^1.5) per material of a touch layout. Hard
# materials stay at or below 4000: at 8000 the shallow contact disc of 2-3 % of presses covers the same
# four pad elements from first contact to the peak, and the area fit has nothing to fit.
STIFFNESS: dict[str, float] = {"silicone": 1000.0, "plush_toy": 600.0, "soft_foam": 400.0, "wood": 4000.0,
                               "brick": 4000.0, "acrylic": 3500.0, "copper": 4000.0}
PRESS_S = 1.4
GAP_S = 0.6
HOLD_S = 0.3
HOVER_CM = 0.2


def touch_layout(path=None) -> Layout:
    """The explore demo's layout (``path``: any exploration layout file)."""
    if path is not None:
        return load_layout(path)
    text = resources.files("acq_synthetic").joinpath("data", TOUCH_LAYOUT).read_text()
    return layout_from_dict(json.loads(text), f"acq_synthetic/data/{TOUCH_LAYOUT}")


def materials_of(layout: Layout) -> tuple[Material, ...]:
    """The layout's materials with their stand-in stiffness."""
    missing = [m for m in layout.materials if m not in STIFFNESS]
    if missing:
        raise ValueError(f"no stand-in stiffness for material(s) {', '.join(missing)}; known: {', '.join(STIFFNESS)}")
    return tuple(Material(m, STIFFNESS[m]) for m in layout.materials)


class NoTargets:
    """A world nobody steers: every press goes to the start position."""

    def received(self) -> list[tuple[int, float, float]]:
        return []


@dataclass
class PressPlan:
    """Shape of every press: ``press_s`` down and up, then a pause of ``gap_s``: ``hold_s`` lifted in place
    (the live loop's answer may still be on its way), the rest gliding to the next position."""

    press_s: float = PRESS_S
    gap_s: float = GAP_S
    hold_s: float = HOLD_S
    hover_cm: float = HOVER_CM

    def __post_init__(self) -> None:
        if min(self.press_s, self.gap_s) <= 0 or not 0 <= self.hold_s < self.gap_s or self.hover_cm < 0:
            raise ValueError("a press plan needs press_s, gap_s > 0, 0 <= hold_s < gap_s and hover_cm >= 0")

    @property
    def period_s(self) -> float:
        return self.press_s + self.gap_s

    @property
    def decide_s(self) -> float:
        """When, in its slot, the next press's position is decided: the glide's start."""
        return self.press_s + self.hold_s


class TouchWorld:
    """Presses on a layout's cells in wall-clock slots, each where the latest target says."""

    def __init__(self, *, seed: int = 0, layout: Layout | None = None, targets=None, start: tuple[float, float] | None = None,
                 plan: PressPlan | None = None) -> None:
        self.seed = seed
        self.layout = layout or touch_layout()
        self.targets = targets if targets is not None else NoTargets()
        self.plan = plan or PressPlan()
        self.period_s = self.plan.period_s
        self.materials = materials_of(self.layout)
        self.start = start if start is not None else self.start_position(seed)
        self._positions: dict[int, tuple[float, float]] = {}
        self._scenarios: dict[tuple[int, bool], SoftnessScenario] = {}

    def start_position(self, seed: int) -> tuple[float, float]:
        """The centre of a cell of the first task's material, drawn from ``seed``: the finger starts on the object."""
        material = self.layout.material_index(next(iter(self.layout.tasks.values())))
        cells = np.flatnonzero(self.layout.truth.ravel() == material)
        x, y = self.layout.centres()[cells[np.random.default_rng([seed, 5]).integers(len(cells))]]
        return float(x), float(y)

    # -- the resources of a simulator's process ------------------------------------------
    def open(self) -> None:
        if hasattr(self.targets, "open"):
            self.targets.open()

    def close(self) -> None:
        if hasattr(self.targets, "close"):
            self.targets.close()

    # -- where and what ------------------------------------------------------------------
    def material_at(self, x: float, y: float) -> int:
        """Index into the layout's materials of the cell under (x, y) (the nearest cell off the board)."""
        ny, nx = self.layout.shape
        c = self.layout.cell_cm
        ix = min(max(int(math.floor(x / c)), 0), nx - 1)
        iy = min(max(int(math.floor(y / c)), 0), ny - 1)
        return int(self.layout.truth[iy, ix])

    def position(self, j: int) -> tuple[float, float]:
        """Where press j goes (decided the first time it is asked, then kept)."""
        if j not in self._positions:
            if len(self._positions) > 64:
                self._positions = {k: v for k, v in self._positions.items() if k >= j - 8}
            cut_ns = int(round(((j - 1) * self.period_s + self.plan.decide_s) * 1e9))
            eligible = [(x, y) for end_ns, x, y in self.targets.received() if end_ns < cut_ns]
            self._positions[j] = eligible[-1] if eligible else self._positions.get(j - 1, self.start)
        return self._positions[j]

    def press(self, j: int) -> Press:
        """Press j (slot j): its position, material and the details drawn from (seed, j)."""
        x, y = self.position(j)
        m = self.material_at(x, y)
        rng = np.random.default_rng([self.seed, 3, j & 0xFFFFFFFF])
        return Press(j * self.period_s, self.plan.press_s, self.plan.gap_s, x, y, m,
                     self.materials[m].stiffness * float(rng.normal(1.0, 0.04)), float(rng.uniform(500.0, 900.0)),
                     float(rng.normal(1.5, 0.05)), (float(rng.uniform(-0.12, 0.12)), float(rng.uniform(-0.12, 0.12))))

    def _glide_from(self, j: int) -> Press:
        """Press j shifted by ``hold_s``, so that the scenario's glide to press j + 1 starts after the hold."""
        p = self.press(j)
        return replace(p, t_start=p.t_start + self.plan.hold_s, pause_s=p.pause_s - self.plan.hold_s)

    def _scenario(self, j: int, gliding: bool) -> SoftnessScenario:
        key = (j, gliding)
        if key not in self._scenarios:
            if len(self._scenarios) > 16:
                self._scenarios.clear()
            presses = [self._glide_from(j), self.press(j + 1)] if gliding else [self.press(j)]
            self._scenarios[key] = SoftnessScenario(presses, self.materials, hover_cm=self.plan.hover_cm,
                                                    seed=int(np.random.default_rng([self.seed, 4, j & 0xFFFFFFFF]).integers(2**31)))
        return self._scenarios[key]

    def block(self, name: str, t_world: Sequence[float] | np.ndarray) -> np.ndarray:
        """Values of ``name`` at wall-clock times ``t_world`` (s)."""
        t = np.asarray(t_world, dtype=np.float64).reshape(-1)
        spec = stream(name)
        out = np.zeros((len(t), *spec.shape), dtype=spec.dtype)
        slot = np.floor(t / self.period_s).astype(np.int64)
        # Only the tracker glides; the pad is off the board during the pause, so the
        # Tekscan's blocks (computed ahead) never decide the next position early.
        gliding = (t - slot * self.period_s > self.plan.decide_s) & (name == TRACKER_STREAM)
        for j in np.unique(slot):
            for g in (False, True):
                sel = (slot == j) & (gliding == g)
                if np.any(sel):
                    out[sel] = self._scenario(int(j), g).block(name, t[sel])
        return out

    def presses_between(self, t0_s: float, t1_s: float) -> list[Press]:
        """The presses whose slot starts in [t0_s, t1_s) (positions as decided so far)."""
        first, last = math.ceil(t0_s / self.period_s), math.ceil(t1_s / self.period_s)
        return [self.press(j) for j in range(first, last)]

