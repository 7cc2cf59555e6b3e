"""The models in ``handle demo``: run on a collected session of a simulated world.

The worlds themselves (the grasp cycles and the softness presses, with their
ground truth) live in :mod:`acq_synthetic.worlds`; :func:`run_on_session` loads a
session with :func:`importers.load_session`, labels it from the world's
parameters, runs the models and writes PNG plots, JSON and CSV into
``<session>/models/``.
"""

from __future__ import annotations

import json
import os
import sys
import time
from collections.abc import Sequence
from typing import Any, TextIO

import numpy as np

from acq_common.errors import ModelError
from acq_synthetic.scenarios import (
    GLOVE_STREAM,
    TRACKER_STREAM,
    GraspScenario,
)
from acq_synthetic.worlds import SCENARIOS, GraspWorld, SoftnessWorld
from formats.catalog import stream
from formats.regions import PRIMITIVES, TACTILE_STREAM, RegionTable, display_name, time_shares

from .grasp import GraspModel, WindowTable, windows_from_stream

OUT_DIR = "models"
GRASP_WINDOW_MS = 250.0
DEFAULT_GRASP_MODEL_WINDOW_MS = 500.0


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
             "softness": (("softness", _softness_scenario),),
             "explore": ()}[scenario]  # the explore demo reports its exploration itself (replay.explore_lab)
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
    levels: list[np.ndarray] = []
    labels: list[str] = []
    t = np.arange(int(seconds * rate_hz)) / rate_hz
    t_ns = (t * 1e9).astype(np.int64)
    for i, prim in enumerate(PRIMITIVES):
        for k in range(repeats):
            sc = GraspScenario.demonstration(prim, seconds, seed=seed * 1000 + 10 * i + k, regions=regions)
            table = windows_from_stream(t_ns, sc.block(TACTILE_STREAM, t), regions=regions, window_ms=window_ms,
                                        label=prim)
            levels.append(table.levels())
            labels += _labels_of(table)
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
        report.say(f"grasp, run {number}: recognised {time_shares(pred)} of the time "
                   f"({len(table)} windows of {model.window_ms:g} ms)")
    report.say("grasp: the model learnt from simulated demonstrations; these built-in signals are not grasps, so "
               "there is nothing true to compare with (the default demo, --scenario grasp, has)")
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


def _labels_of(table: WindowTable) -> list[str]:
    assert table.labels is not None  # a table of labelled windows (windows_from_stream(label=...), _labelled_windows)
    return table.labels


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
        train = [(test_n, WindowTable(whole.t_ns[:half], whole.means[:half], _labels_of(whole)[:half]), pure[:half])]
        test = WindowTable(whole.t_ns[half:], whole.means[half:], _labels_of(whole)[half:])
        test_pure = pure[half:]
        how = f"one run: trained on the first half of run {test_n}, inferred on the second"
    levels = np.concatenate([t.levels()[p] for _, t, p in train])
    labels = [lab for _, t, p in train for lab, ok in zip(_labels_of(t), p) if ok]
    if not labels:
        raise ValueError("no training window holds a single primitive; record longer runs")
    seen = sorted(set(labels), key=PRIMITIVES.index)
    model = GraspModel.train(levels, labels, window_ms=window_ms, classes=seen)
    model.save(report.path("grasp-model.json"))
    for n, t, _ in train:
        t.to_csv(report.path(f"grasp-windows-run-{n:03d}.csv"))
    post, pred = model.infer(test)
    _write_posterior_csv(report.path(f"grasp-infer-run-{test_n:03d}.csv"), test, post, pred, model.classes, test.labels)
    conf = confusion(_labels_of(test), pred, PRIMITIVES)
    truth, predicted = np.array(test.labels), np.array(pred)
    accuracy = float(np.mean(truth == predicted))
    pure_acc = float(np.mean(truth[test_pure] == predicted[test_pure])) if test_pure.any() else None
    report.plot("grasp-sequence.png", plot_primitive_sequence, test.t_ns, post, model.classes, truth=test.labels,
                title=f"run {test_n}: recognised vs true primitive ({how})")
    report.plot("grasp-confusion.png", plot_confusion, conf, [c.replace("Primitive_", "P") for c in PRIMITIVES],
                title=f"grasp primitives, run {test_n} (rows true)")
    missing = [p for p in PRIMITIVES if p not in seen]
    report.say(f"grasp, run {test_n}: the hand held {time_shares(test.labels)} of the time")
    report.say(f"grasp, run {test_n}: the model recognised {time_shares(pred)} of the time")
    report.say(f"grasp: right grasp in {100 * accuracy:.0f} % of the {len(test)} windows of {window_ms:g} ms"
               + (f" ({100 * pure_acc:.0f} % of the {int(test_pure.sum())} that hold one grasp throughout)"
                  if pure_acc is not None else "") + f"; {how}, {len(labels)} training windows")
    if missing:
        report.say(f"grasp: never held in the training windows: {', '.join(map(display_name, missing))} (runs shorter than the "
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
    from .plots import new_figure

    fig = new_figure(10, 4)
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

    fits: dict[int, list] = {}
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
    from .plots import new_figure

    fig = new_figure(9, 4)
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
