"""The models in ``handle demo``: simulated physical scenarios for the lab's
simulators, and the models run on a collected session.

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
  every cycle (:class:`models.scenarios.GraspScenario` variations); it drives
  ``tekscan/pressure`` and a consistent ``cyberglove/joints``. A run of 8 s
  or more holds every primitive for a full second.
- ``softness``: the index fingertip presses a two-material object (soft for
  x < 24 cm, hard for x >= 24 cm, 8 x 4 cm) in 1-s slots, alternating sides
  (:class:`models.scenarios.SoftnessScenario` Hertz contact); it drives the
  pad of ``tekscan/pressure`` and station 1 of ``polhemus/pose``. Each press
  is labelled by where it was made, as on a reference object of known layout.

:func:`run_on_session` loads a session with :func:`importers.load_session`,
runs the models and writes PNG plots, JSON and CSV into
``<session>/models/``.
"""

from __future__ import annotations

import json
import os
import sys
import time
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any, TextIO

import numpy as np

from formats.catalog import stream

from .errors import ModelError
from .grasp import PRIMITIVES, GraspModel, WindowTable, windows_from_stream
from .regions import TACTILE_STREAM, RegionTable
from .scenarios import (
    GLOVE_STREAM, REFERENCE_MATERIALS, TRACKER_STREAM, GraspScenario, Material, Press, SoftnessScenario,
)

SCENARIOS = ("grasp", "softness")
SCENARIO_DEVICES = {"grasp": ("tekscan", "cyberglove"), "softness": ("tekscan", "polhemus")}
# Run length (s) for a convincing demo: every grasp held for a full second in
# each run; for softness, 2 runs give about 8 presses of each material.
RECOMMENDED_RUN_S = {"grasp": 8.0, "softness": 8.0}
OUT_DIR = "models"
GRASP_SEGMENT_S = 1.0
GRASP_WINDOW_MS = 250.0
PRESS_SLOT_S = 1.0
PRESSES_PER_CYCLE = 8
OBJECT_X_CM = (20.0, 28.0)
OBJECT_Y_CM = (-2.0, 2.0)
OBJECT_SPLIT_X_CM = 24.0
DEFAULT_GRASP_MODEL_WINDOW_MS = 500.0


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

    def __init__(self, world: CyclicWorld, clock: WorldClock | None = None) -> None:
        self.world = world
        self.clock = clock or WorldClock()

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


def make_world(scenario: str, *, seed: int = 0, **params) -> CyclicWorld:
    """The world of ``scenario`` ("grasp" or "softness"); ``params`` go to its constructor."""
    if scenario == "grasp":
        return GraspWorld(seed=seed, **params)
    if scenario == "softness":
        return SoftnessWorld(seed=seed, **params)
    raise ValueError(f"unknown scenario {scenario!r}; choose one of {', '.join(SCENARIOS)}")


DESCRIPTIONS = {
    "grasp": "the hand holds seven grasp primitives for 1 s each, in a 7-s cycle (tekscan pad, cyberglove flexion)",
    "softness": "the fingertip presses a soft|hard object once a second, alternating sides (tekscan pad, polhemus "
                "station 1)",
}


def describe_scenario(scenario: str) -> str:
    """One line saying what ``scenario`` simulates and on which devices."""
    if scenario not in DESCRIPTIONS:
        raise ValueError(f"unknown scenario {scenario!r}; choose one of {', '.join(SCENARIOS)}")
    return DESCRIPTIONS[scenario]


def scenario_sources(scenario: str, *, seed: int = 0, **params) -> dict[str, DeviceView]:
    """Signal sources for the simulators of ``scenario``, keyed by device name.

    ``grasp``: ``tekscan`` and ``cyberglove``; ``softness``: ``tekscan`` and
    ``polhemus``. Each device gets its own view (and its own copy of the
    world, so simulator threads share nothing). Pass them as
    ``LocalLab(sources=...)``; the simulators' nominal rates are fine.
    """
    if scenario not in SCENARIO_DEVICES:
        raise ValueError(f"unknown scenario {scenario!r}; choose one of {', '.join(SCENARIOS)}")
    return {dev: DeviceView(make_world(scenario, seed=seed, **params)) for dev in SCENARIO_DEVICES[scenario]}


# --- running the models on a session ----------------------------------------------------
class _Report:
    """Messages for the terminal and ``summary.json``; the plots made."""

    def __init__(self, out_dir: str, out: TextIO | None) -> None:
        self.out_dir = out_dir
        self.out = out if out is not None else sys.stdout
        self.plots: list[str] = []
        self.summary: dict[str, Any] = {"skipped": []}

    def say(self, text: str) -> None:
        self.out.write(f"  models: {text}\n")
        self.out.flush()

    def skip(self, part: str, why: str) -> None:
        self.summary["skipped"].append({"part": part, "why": why})
        self.say(f"{part} skipped: {why}")

    def path(self, name: str) -> str:
        return os.path.join(self.out_dir, name)

    def plot(self, name: str, draw, *args, **kw) -> None:
        path = self.path(name)
        draw(*args, path, **kw)
        self.plots.append(path)

    def write_json(self, name: str, data: Any) -> str:
        path = self.path(name)
        with open(path, "w", encoding="utf-8") as f:
            json.dump(data, f, indent=1)
            f.write("\n")
        return path


def run_on_session(session_dir: str, scenario: str | None = None, *, out: TextIO | None = None,
                   seed: int = 0, **params) -> list[str]:
    """Run the models on a collected session; returns the PNG plots written.

    Everything goes to ``<session_dir>/models/``: plots, ``summary.json`` and
    the tables and models behind them. ``scenario`` (``"grasp"``,
    ``"softness"``, with the ``seed`` and ``params`` given to
    :func:`scenario_sources`) says which simulated world was recorded, so
    recordings can be labelled with its ground truth; without it (the
    built-in synthetic signals, no ground truth) a grasp model trained on
    simulated demonstrations is run on every Tekscan recording. Nothing here
    raises: what cannot be done is reported on ``out`` (default stdout) and
    in ``summary.json``.
    """
    out_dir = os.path.join(session_dir, OUT_DIR)
    report = _Report(out_dir, out)
    t0 = time.monotonic()
    try:
        if scenario is not None and scenario not in SCENARIOS:
            raise ValueError(f"unknown scenario {scenario!r}; choose one of {', '.join(SCENARIOS)}")
        from importers import load_session

        session = load_session(session_dir, strict=False)
        os.makedirs(out_dir, exist_ok=True)
    except Exception as exc:  # the demo's recordings are kept whatever happens here
        report.skip("models", f"{type(exc).__name__}: {exc}")
        return report.plots
    report.summary.update(session=session.name, scenario=scenario, seed=seed, params=params,
                          problems=session.problems)
    parts = {None: (("grasp", _grasp_default), ("softness", _softness_default)),
             "grasp": (("grasp", _grasp_scenario),),
             "softness": (("softness", _softness_scenario),)}[scenario]
    for name, part in parts:
        try:
            report.summary[name] = part(session, report, seed=seed, **params)
        except Exception as exc:
            report.skip(name, f"{type(exc).__name__}: {exc}")
    report.summary["seconds"] = round(time.monotonic() - t0, 3)
    report.write_json("summary.json", _jsonable(report.summary))
    return report.plots


def _jsonable(x):
    if isinstance(x, dict):
        return {str(k): _jsonable(v) for k, v in x.items()}
    if isinstance(x, (list, tuple)):
        return [_jsonable(v) for v in x]
    if isinstance(x, np.ndarray):
        return _jsonable(x.tolist())
    if isinstance(x, np.generic):
        return x.item()
    return x


def _runs_with(session, stream_name: str) -> list[tuple[int, Any]]:
    """(run number, recording) of every run's recording holding samples of ``stream_name``."""
    found = []
    for run in session:
        for cid in sorted(run.clients):
            data = run.clients[cid].streams.get(stream_name)
            if data is not None and len(data):
                found.append((run.number, run.clients[cid]))
                break
    return found


def counter_times(data, rate_hz: float) -> tuple[np.ndarray, float]:
    """Sample times from the sample counter at the device's rate, and the host stamps' largest lag (ms).

    The devices send at a fixed rate, but on a loaded host the clients'
    stamps lag by up to a few hundred ms and then catch up in a burst. The
    counter (``seq``) at ``rate_hz`` anchored at the least-delayed sample
    gives each sample's send time back. Streams whose counter does not
    increase keep their stamps (lag reported as NaN).
    """
    seq = np.asarray(data.seq, dtype=np.int64)
    t = np.asarray(data.t_ns, dtype=np.int64)
    if len(t) < 2 or not rate_hz > 0 or np.any(np.diff(seq) <= 0):
        return t, float("nan")
    ideal = np.rint((seq - seq[0]) * (1e9 / rate_hz)).astype(np.int64)
    offset = int(np.min(t - ideal))
    return offset + ideal, float(np.max(t - ideal - offset) / 1e6)


def _timed(rec, name: str, report: "_Report", run: int):
    """``rec.streams[name]`` with :func:`counter_times`; the lag goes into the summary."""
    from dataclasses import replace

    data = rec.streams[name]
    rate = (rec.header.config or {}).get("rate_hz") or stream(name).rate_hz
    t, lag = counter_times(data, float(rate))
    report.summary.setdefault("host_stamp_lag_ms", {})[f"run-{run:03d}/{name}"] = None if np.isnan(lag) else round(lag, 1)
    return replace(data, t_ns=t)


# -- grasp ---------------------------------------------------------------------------------
def demonstration_model(*, seconds: float = 2.0, repeats: int = 3, rate_hz: float = 500.0,
                        window_ms: float = DEFAULT_GRASP_MODEL_WINDOW_MS, seed: int = 0) -> GraspModel:
    """A grasp model trained on simulated demonstrations of every primitive, in memory."""
    regions = RegionTable.load()
    levels, labels = [], []
    t = np.arange(int(seconds * rate_hz)) / rate_hz
    t_ns = (t * 1e9).astype(np.int64)
    for i, prim in enumerate(PRIMITIVES):
        for k in range(repeats):
            sc = GraspScenario.demonstration(prim, seconds, seed=seed * 1000 + 10 * i + k, regions=regions)
            table = windows_from_stream(t_ns, sc.block(TACTILE_STREAM, t), regions=regions, window_ms=window_ms,
                                        label=prim)
            levels.append(table.levels())
            labels += table.labels
    return GraspModel.train(np.concatenate(levels), labels, window_ms=window_ms, classes=PRIMITIVES,
                            region_names=regions.names)


def _grasp_default(session, report: _Report, *, seed: int = 0) -> dict:
    from .plots import plot_primitive_sequence

    found = _runs_with(session, TACTILE_STREAM)
    if not found:
        report.skip("grasp", f"no recording with {TACTILE_STREAM} samples in this session")
        return {}
    model = demonstration_model(seed=seed)
    model.save(report.path("grasp-model.json"))
    runs = {}
    for number, rec in found:
        data = _timed(rec, TACTILE_STREAM, report, number)
        try:
            table = windows_from_stream(data.t_ns, data.values, window_ms=model.window_ms)
        except ModelError as exc:
            report.skip(f"grasp, run {number}", str(exc))
            continue
        post, pred = model.infer(table)
        stem = f"grasp-run-{number:03d}"
        _write_posterior_csv(report.path(stem + ".csv"), table, post, pred, model.classes)
        report.plot(stem + ".png", plot_primitive_sequence, table.t_ns, post, model.classes,
                    title=f"run {number}: recognised grasp primitives (built-in signals, no ground truth)")
        share = {c: round(pred.count(c) / len(pred), 3) for c in model.classes if c in pred}
        runs[number] = {"windows": len(table), "map_share": share}
        report.say(f"grasp, run {number}: {len(table)} windows; MAP " +
                   ", ".join(f"{c.replace('Primitive_', 'P')} {v:.0%}" for c, v in share.items()))
    report.say("grasp model trained on simulated demonstrations; the built-in signals are not grasps, so there is no "
               "accuracy to report (use a grasp scenario for that)")
    return {"model": "simulated demonstrations", "window_ms": model.window_ms, "runs": runs}


def _write_posterior_csv(path: str, table: WindowTable, post: np.ndarray, pred: Sequence[str], classes,
                         truth: Sequence[str] | None = None) -> None:
    head = ["t_ns", *(["truth"] if truth is not None else []), "map", *(f"p_{c}" for c in classes)]
    lines = [",".join(head)]
    for i in range(len(table)):
        lines.append(",".join([str(int(table.t_ns[i]))] + ([truth[i]] if truth is not None else []) + [pred[i]]
                              + [f"{v:.6f}" for v in post[i]]))
    with open(path, "w", encoding="utf-8") as f:
        f.write("\n".join(lines) + "\n")


def _labelled_windows(world: GraspWorld, data, window_ms: float) -> tuple[WindowTable, np.ndarray]:
    """Windows of a tactile stream labelled by the world (at the window centre); mask of one-primitive windows."""
    table = windows_from_stream(data.t_ns, data.values, window_ms=window_ms)
    start = table.t_ns / 1e9
    table.labels = world.labels_at(start + window_ms / 2e3)
    return table, world.one_primitive(start, start + window_ms / 1e3)


def _grasp_scenario(session, report: _Report, *, seed: int = 0, window_ms: float = GRASP_WINDOW_MS, **params) -> dict:
    from .plots import plot_confusion, plot_primitive_sequence
    from .stats import confusion, format_confusion

    found = _runs_with(session, TACTILE_STREAM)
    if not found:
        report.skip("grasp", f"no recording with {TACTILE_STREAM} samples in this session")
        return {}
    world = GraspWorld(seed=seed, **params)
    tables = [(n, *_labelled_windows(world, _timed(rec, TACTILE_STREAM, report, n), window_ms)) for n, rec in found]
    if len(tables) > 1:
        train = tables[:-1]
        test_n, test, test_pure = tables[-1]
        how = f"trained on run(s) {', '.join(str(n) for n, _, _ in train)}, inferred on run {test_n}"
    else:
        test_n, whole, pure = tables[0]
        half = len(whole) // 2
        train = [(test_n, WindowTable(whole.t_ns[:half], whole.means[:half], whole.labels[:half]), pure[:half])]
        test = WindowTable(whole.t_ns[half:], whole.means[half:], whole.labels[half:])
        test_pure = pure[half:]
        how = f"one run: trained on the first half of run {test_n}, inferred on the second"
    levels = np.concatenate([t.levels()[p] for _, t, p in train])
    labels = [lab for _, t, p in train for lab, ok in zip(t.labels, p) if ok]
    if not labels:
        raise ValueError("no training window holds a single primitive; record longer runs")
    seen = sorted(set(labels), key=PRIMITIVES.index)
    model = GraspModel.train(levels, labels, window_ms=window_ms, classes=seen)
    model.save(report.path("grasp-model.json"))
    for n, t, _ in train:
        t.to_csv(report.path(f"grasp-windows-run-{n:03d}.csv"))
    post, pred = model.infer(test)
    _write_posterior_csv(report.path(f"grasp-infer-run-{test_n:03d}.csv"), test, post, pred, model.classes, test.labels)
    conf = confusion(test.labels, pred, PRIMITIVES)
    truth, predicted = np.array(test.labels), np.array(pred)
    accuracy = float(np.mean(truth == predicted))
    pure_acc = float(np.mean(truth[test_pure] == predicted[test_pure])) if test_pure.any() else None
    report.plot("grasp-sequence.png", plot_primitive_sequence, test.t_ns, post, model.classes, truth=test.labels,
                title=f"run {test_n}: recognised vs true primitive ({how})")
    report.plot("grasp-confusion.png", plot_confusion, conf, [c.replace("Primitive_", "P") for c in PRIMITIVES],
                title=f"grasp primitives, run {test_n} (rows true)")
    missing = [p for p in PRIMITIVES if p not in seen]
    report.say(f"grasp: {how}; {len(labels)} training windows of {window_ms:g} ms; accuracy {accuracy:.1%} over "
               f"{len(test)} windows" + (f", {pure_acc:.1%} on the {int(test_pure.sum())} holding one primitive"
                                          if pure_acc is not None else ""))
    if missing:
        report.say(f"grasp: never held in the training windows: {', '.join(missing)} (runs shorter than the "
                   f"{world.period_s:g}-s cycle); those windows cannot be recognised")
    result = {"how": how, "window_ms": window_ms, "training_windows": len(labels), "classes": list(seen),
              "missing_from_training": missing, "test_run": test_n, "test_windows": len(test),
              "accuracy": accuracy, "accuracy_one_primitive": pure_acc, "labels": list(PRIMITIVES),
              "confusion": conf, "confusion_text": format_confusion(conf, PRIMITIVES)}
    glove = _glove_check(session, test_n, test, report)
    if glove:
        result["glove"] = glove
    return result


def _glove_check(session, run_number: int, table: WindowTable, report: _Report) -> dict | None:
    """Finger flexion from the glove against tactile activation, over the same windows."""
    run = session.runs.get(run_number)
    rec = next((r for r in run.clients.values() if len(r.streams.get(GLOVE_STREAM, ()))), None) if run else None
    if rec is None:
        return None
    data = _timed(rec, GLOVE_STREAM, report, run_number)
    width_ns = int(round((table.t_ns[1] - table.t_ns[0]) if len(table) > 1 else 250e6))
    idx = np.searchsorted(table.t_ns, data.t_ns, side="right") - 1
    ok = (idx >= 0) & (data.t_ns < table.t_ns[np.maximum(idx, 0)] + width_ns)
    flex = np.asarray(data.values, dtype=np.float64).reshape(len(data), -1).mean(axis=1)
    sums = np.bincount(idx[ok], weights=flex[ok], minlength=len(table))
    counts = np.bincount(idx[ok], minlength=len(table))
    have = counts > 0
    if have.sum() < 3:
        return None
    glove = sums[have] / counts[have]
    tactile = table.means[have].mean(axis=1)
    r = float(np.corrcoef(glove, tactile)[0, 1])
    report.plot("grasp-glove.png", _plot_glove, (table.t_ns[have] - table.t_ns[0]) / 1e9, tactile, glove,
                title=f"run {run_number}: tactile activation and glove flexion (r = {r:.2f})")
    report.say(f"grasp: glove flexion follows tactile activation, correlation {r:.2f} over {int(have.sum())} windows")
    return {"windows": int(have.sum()), "correlation": r}


def _plot_glove(t: np.ndarray, tactile: np.ndarray, glove: np.ndarray, path: str, *, title: str) -> None:
    from .plots import _figure

    fig = _figure(10, 4)
    top, bottom = fig.subplots(2, 1, sharex=True)
    top.step(t, tactile, where="post", color="tab:red")
    top.set_ylabel("mean region\npressure (raw)")
    top.set_title(title)
    bottom.step(t, glove, where="post", color="tab:green")
    bottom.set_ylabel("mean joint\nsensor (raw)")
    bottom.set_xlabel("time since first window (s)")
    fig.savefig(path)


# -- softness ----------------------------------------------------------------------------
def _pairs(session) -> list[tuple[int, Any, Any]]:
    """(run number, tactile recording, tracker recording) of every run holding both."""
    out = []
    for run in session:
        tac = [r for r in run.clients.values() if len(r.streams.get(TACTILE_STREAM, ()))]
        trk = [r for r in run.clients.values() if len(r.streams.get(TRACKER_STREAM, ()))]
        if len(tac) == 1 and len(trk) == 1:
            out.append((run.number, tac[0], trk[0]))
    return out


def _softness_default(session, report: _Report, **_) -> dict:
    from .softness import detect_presses, pair_recordings

    pairs = _pairs(session)
    if not pairs:
        report.skip("softness", f"no run with both {TACTILE_STREAM} and {TRACKER_STREAM}: nothing to pair")
        return {}
    cycles = {n: len(detect_presses(pair_recordings(tac, trk).c_P)) for n, tac, trk in pairs}
    report.skip("softness", "the built-in signals are no fingertip presses on reference materials "
                f"(pad contact cycles per run: {cycles}); there is nothing to calibrate a softness model on "
                "(the softness scenario presses a two-material object)")
    return {"pad_contact_cycles": cycles}


def _fit_runs(world: SoftnessWorld, pairs, report: _Report) -> dict[int, list]:
    from dataclasses import replace

    from .softness import NoContactError, NotEnoughDataError, fit_presses, pair_streams

    fits = {}
    for n, tac, trk in pairs:
        skipped: list[str] = []
        try:
            t_tac, t_trk = _timed(tac, TACTILE_STREAM, report, n), _timed(trk, TRACKER_STREAM, report, n)
            series = pair_streams(t_tac.t_ns, t_tac.values, t_trk.t_ns, t_trk.values)
            presses = fit_presses(series, skipped=skipped)
        except (NoContactError, NotEnoughDataError) as exc:
            report.say(f"softness, run {n}: no press fitted ({exc})")
            fits[n] = []
            continue
        # A press already in contact when the run starts has no contact onset
        # (its indentation has no zero), one cut before its peak no full press phase.
        cut = [p for p in presses if p.t_start_ns <= series.t_ns[0] or p.t_peak_ns >= series.t_ns[-1]]
        presses = [p for p in presses if p not in cut]
        skipped += [f"press at t_ns {p.t_start_ns} cut by the run's start or end" for p in cut]
        fits[n] = [replace(p, material=world.obj.name_at(p.x_cm, p.y_cm)) for p in presses]
        if skipped:
            report.say(f"softness, run {n}: left out {len(skipped)} cycle(s): {'; '.join(skipped)}")
    return fits


def _per_material(presses) -> dict[str, int]:
    out: dict[str, int] = {}
    for p in presses:
        out[p.material] = out.get(p.material, 0) + 1
    return dict(sorted(out.items()))


def _softness_scenario(session, report: _Report, *, seed: int = 0, **params) -> dict:
    from .softness import write_presses

    pairs = _pairs(session)
    if not pairs:
        report.skip("softness", f"no run with both {TACTILE_STREAM} and {TRACKER_STREAM}")
        return {}
    world = SoftnessWorld(seed=seed, **params)
    fits = _fit_runs(world, pairs, report)
    presses = [p for n in sorted(fits) for p in fits[n]]
    write_presses(report.path("softness-presses.csv"), presses)
    counts = _per_material(presses)
    result: dict[str, Any] = {"presses": len(presses), "per_material": counts,
                              "per_run": {n: len(v) for n, v in fits.items()}}
    report.say(f"softness: {len(presses)} presses fitted over {len(pairs)} run(s): {counts}")
    if len(counts) < 2:
        report.skip("softness model", f"presses on {len(counts)} material(s) only; two are needed")
        return result
    report.plot("softness-presses.png", _plot_presses, presses)
    if min(counts.values()) >= 3:
        result["leave_one_out"] = _loo(presses, report)
    else:
        report.skip("softness leave-one-out", f"needs 3 presses per material, have {counts}")
    result["map"] = _haptic_map(world, fits, report)
    return result


def _loo(presses, report: _Report) -> dict:
    from .plots import plot_confusion
    from .softness import leave_one_out
    from .stats import format_confusion

    materials, _, _, conf = leave_one_out(presses)
    acc = float(np.trace(conf) / conf.sum())
    report.plot("softness-loo.png", plot_confusion, conf, list(materials),
                title=f"softness, leave-one-out (accuracy {acc:.0%})")
    report.say(f"softness: leave-one-out accuracy {acc:.1%} over {int(conf.sum())} presses")
    return {"materials": list(materials), "confusion": conf, "accuracy": acc,
            "confusion_text": format_confusion(conf, list(materials))}


def _haptic_map(world: SoftnessWorld, fits: dict[int, list], report: _Report) -> dict:
    """The object's haptic map from every press. With 3 presses per material each
    press enters the map with the likelihood of a model trained on all the other
    presses (leave-one-out), so no press is judged by a model that has seen it;
    with fewer, the model of all presses is used (in-sample, and said so)."""
    from .haptic_grid import HapticGrid, map_index
    from .plots import plot_haptic_maps
    from .softness import SoftnessModel

    mapped = [p for n in sorted(fits) for p in fits[n]]
    model = SoftnessModel.train(mapped)
    model.save(report.path("softness-model.json"))
    if min(_per_material(mapped).values()) >= 3:
        loglik = np.vstack([SoftnessModel.train(mapped[:i] + mapped[i + 1:]).press_log_likelihood([p])
                            for i, p in enumerate(mapped)])
        how = "each press judged by a model of all the other presses"
    else:
        loglik = model.press_log_likelihood(mapped)
        how = "in-sample: fewer than 3 presses of a material"
    obj = world.obj
    grid = HapticGrid.create(model.materials, (obj.x_cm[0], obj.x_cm[1] - 1e-6), (obj.y_cm[0], obj.y_cm[1] - 1e-6), 1.0)
    grid.update(np.array([p.x_cm for p in mapped]), np.array([p.y_cm for p in mapped]), loglik)
    extrapolated = grid.extrapolated()
    xc, yc = grid.cell_centres()
    truth = np.array([[model.materials.index(obj.name_at(x, y)) for x in xc] for y in yc])
    explored = grid.explored
    full = map_index(extrapolated)
    decided = full >= 0
    result = {"how": how, "cells": int(explored.size), "explored": int(explored.sum()),
              "explored_correct": int((grid.map_index()[explored] == truth[explored]).sum()),
              "decided_after_extrapolation": int(decided.sum()),
              "decided_correct_after_extrapolation": int((full[decided] == truth[decided]).sum()),
              "mean_entropy_bits": float(grid.entropy().mean()),
              "materials": list(model.materials), "map": grid.map_index(), "map_extrapolated": full, "truth": truth}
    report.plot("haptic-map.png", plot_haptic_maps, grid, extrapolated)
    report.say(f"softness map ({how}): {result['explored_correct']}/{result['explored']} explored cells right; after "
               f"extrapolation {result['decided_correct_after_extrapolation']}/{result['decided_after_extrapolation']} "
               f"decided cells right of {result['cells']}")
    return result


def _plot_presses(presses, path: str) -> None:
    from .plots import _figure

    fig = _figure(9, 4)
    left, right = fig.subplots(1, 2)
    for k, m in enumerate(sorted({p.material for p in presses})):
        rows = [p for p in presses if p.material == m]
        left.scatter([p.n1 for p in rows], [p.a1 for p in rows], color=f"C{k}", label=f"{m} ({len(rows)})")
        right.scatter([p.depth_cm for p in rows], [p.peak_cP for p in rows], color=f"C{k}", label=m)
    left.set_xscale("log")
    left.set_xlabel("n1 (kinesthetic stiffness, raw / cm^1.5)")
    left.set_ylabel("a1 (cutaneous, raw / cm^3)")
    left.legend(fontsize=8)
    left.set_title("fitted presses")
    right.set_xlabel("indentation at peak (cm)")
    right.set_ylabel("peak c_P (raw)")
    right.set_title("how deep each press went")
    fig.savefig(path)
