"""The models' side of ``handle demo --scenario explore``.

:func:`touch_model` trains the softness model the live loop uses, from
presses of the touch world (:mod:`acq_synthetic.touch_world`) on each material,
sampled at the clients' live rate as the live loop sees them.
:func:`exploration_report` turns what a live exploration published (its
targets and last grid), the presses found again in the recording, and the
layout's ground truth into the demo's result: cells explored, materials
perceived against the truth, Γ after every press, whether each press went
where the target before it said, and the time from each press's release
sample to its target.
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any

import numpy as np

from acq_common.errors import ModelError
from acq_synthetic.exploration_world import Layout
from acq_synthetic.scenarios import TRACKER_STREAM
from acq_synthetic.touch_world import PressPlan, TouchWorld
from formats.regions import TACTILE_STREAM, FingertipPad

from ..softness import (
    MIN_PRESS_SAMPLES,
    ContactSeries,
    PressFit,
    PressSegment,
    SoftnessModel,
    contact_cycles,
    contact_features,
    fit_press,
    fit_presses,
    station_positions,
)
from .loop import BORDER_BAND_CM, GammaTracker

LIVE_RATE_HZ = 30.0  # the clients' default live rate
TRAINING_PRESSES = 12
END_MARGIN_S = 0.2  # a press released this close to the recording's end may not have reached the live loop


def touch_model(layout: Layout, *, rate_hz: float = LIVE_RATE_HZ, presses: int = TRAINING_PRESSES, seed: int = 0,
                plan: PressPlan | None = None, pad: FingertipPad | None = None) -> SoftnessModel:
    """A softness model of the layout's materials from ``presses`` simulated presses on each, seen at ``rate_hz``."""
    pad = pad or FingertipPad.load()
    fits: list[PressFit] = []
    centres = layout.centres()
    for m, name in enumerate(layout.materials):
        cells = np.flatnonzero(layout.truth.ravel() == m)
        if not len(cells):
            raise ModelError(f"material {name} covers no cell of the layout: nothing to train it on")
        x, y = centres[cells[len(cells) // 2]]
        world = TouchWorld(seed=seed * 1000 + m + 1, layout=layout, start=(float(x), float(y)), plan=plan)
        t0 = 1_000_000.0 * world.period_s  # any slot: the world keeps pressing its start cell
        t = t0 + np.arange(0.0, presses * world.period_s, 1.0 / rate_hz)
        c_p, c_a = contact_features(pad.take(world.block(TACTILE_STREAM, t).astype(np.float64)), pad.element_area_cm2)
        xyz = station_positions(world.block(TRACKER_STREAM, t))
        fits += fit_presses(ContactSeries(np.rint(t * 1e9).astype(np.int64), c_p, c_a, xyz), material=name)
    return SoftnessModel.train(fits)


def complete_presses(series: ContactSeries, *, margin_s: float = END_MARGIN_S) -> list[PressFit]:
    """The presses of a recorded series that lie wholly inside it: begun after its first sample, released at
    least ``margin_s`` before its last (a run cuts presses at its start and stop). Degenerate fits are left out."""
    out: list[PressFit] = []
    if not len(series):
        return out
    last_ns = int(series.t_ns[-1]) - int(margin_s * 1e9)
    for s, e in contact_cycles(series.c_P):
        if s == 0 or e >= len(series) or int(series.t_ns[e]) > last_ns:
            continue
        seg = PressSegment(s, s + int(np.argmax(series.c_P[s:e])), e)
        if seg.n_press < MIN_PRESS_SAMPLES:
            continue
        try:
            out.append(fit_press(series, seg))
        except ModelError:
            continue
    return out


def _flat(cell: Sequence[int], nx: int) -> int:
    return int(cell[0]) * nx + int(cell[1])


def exploration_report(layout: Layout, task_material: str, targets: Sequence[dict], grid: dict | None,
                       recorded: Sequence[PressFit] = (), arrivals_ns: Sequence[int] = (),
                       plan: PressPlan | None = None) -> dict[str, Any]:
    """The result of one live exploration against the layout's truth (JSON-able).

    ``targets`` are the messages of ``<prefix>/explore/target`` in order,
    ``grid`` the last ``<prefix>/explore/grid``, ``recorded`` the presses
    fitted from the run's recording, ``arrivals_ns`` when each target
    arrived (host clock, the clock of the samples' timestamps), ``plan`` the
    touch world's press timing (when it decides where the next press goes).
    """
    ny, nx = layout.shape
    task = layout.material_index(task_material)
    border = layout.border_cells(task)
    gamma = GammaTracker(layout.centres(), border)
    path = [_flat(t["press_cell"], nx) for t in targets]
    curve = [round(gamma.visit(c), 2) for c in path]
    report: dict[str, Any] = {
        "task_material": task_material, "cells": ny * nx, "border_cells": int(border.sum()),
        "presses": len(targets), "distinct_cells": len(set(path)), "path": [list(t["press_cell"]) for t in targets],
        "gamma": curve, "on_border": sum(gamma.to_border(c) <= BORDER_BAND_CM for c in path),
        "next": [list(t["next_cell"]) for t in targets],
    }
    numbers = [int(t["press"]) for t in targets if "press" in t]
    report["targets_missed"] = (numbers[-1] - numbers[0] + 1 - len(numbers)) if numbers else 0  # by the subscriber
    report["perception"] = _perception(layout, grid)
    report["recording"] = _recording_check(layout, targets, recorded, arrivals_ns, plan or PressPlan())
    lat = [a - int(t["press_end_ns"]) for t, a in zip(targets, arrivals_ns)]
    report["latency_ms"] = [round(v / 1e6, 1) for v in lat]
    # of which: release sample -> the explorer publishing (client, router, explorer), as the explorer stamped it
    report["to_publish_ms"] = [round((int(t["published_ns"]) - int(t["press_end_ns"])) / 1e6, 1) for t in targets if "published_ns" in t]
    return report


def _perception(layout: Layout, grid: dict | None) -> dict[str, Any]:
    """Per explored cell: the grid's MAP material against the layout's."""
    if grid is None:
        return {"explored": 0, "correct": 0, "per_material": {}, "cells": []}
    mp = np.asarray(grid["map"])
    presses = np.asarray(grid["presses"])
    if mp.shape != layout.shape:
        raise ModelError(f"the live grid {mp.shape} does not match the layout {layout.shape}")
    names = grid["materials"]
    cells, per = [], {m: [0, 0] for m in layout.materials}
    for iy, ix in zip(*np.nonzero(presses > 0)):
        truth = layout.materials[int(layout.truth[iy, ix])]
        seen = names[int(mp[iy, ix])] if mp[iy, ix] >= 0 else "undecided"
        per[truth][0] += seen == truth
        per[truth][1] += 1
        cells.append({"cell": [int(iy), int(ix)], "truth": truth, "perceived": seen})
    return {"explored": len(cells), "correct": sum(c["truth"] == c["perceived"] for c in cells),
            "per_material": {m: {"correct": c, "explored": n} for m, (c, n) in per.items() if n}, "cells": cells}


def _recording_check(layout: Layout, targets: Sequence[dict], recorded: Sequence[PressFit], arrivals_ns: Sequence[int],
                     plan: PressPlan) -> dict[str, Any]:
    """Did each recorded press get a target, and did it go where the target before it said?

    The world decides press j's position when slot j - 1's glide begins; a
    target that arrived after that (``late``) could not steer it, and is not
    held against it.
    """
    ends = np.array([int(t["press_end_ns"]) for t in targets], dtype=np.int64)
    arrived = list(arrivals_ns) + [None] * (len(targets) - len(arrivals_ns))
    c = layout.cell_cm
    rows, answered, steered, at_target, late = [], 0, 0, 0, 0
    starts = [p.t_start_ns for p in recorded] + [np.iinfo(np.int64).max]
    for k, p in enumerate(recorded):
        cell = [int(np.floor(p.y_cm / c)), int(np.floor(p.x_cm / c))]
        mine = np.flatnonzero((ends >= p.t_peak_ns) & (ends < starts[k + 1]))
        before = np.flatnonzero(ends < p.t_start_ns)
        row: dict[str, Any] = {"cell": cell, "x_cm": round(p.x_cm, 2), "y_cm": round(p.y_cm, 2),
                               "target": bool(len(mine))}
        answered += bool(len(mine))
        if len(before):
            b = int(before[-1])
            slot = int(np.floor(p.t_start_ns / 1e9 / plan.period_s))
            decided_ns = ((slot - 1) * plan.period_s + plan.decide_s) * 1e9
            arrival = arrived[b]
            if arrival is not None and arrival > decided_ns:
                row["late"] = True
                late += 1
            else:
                row["asked"] = list(targets[b]["next_cell"])
                steered += 1
                at_target += row["asked"] == cell
        rows.append(row)
    ny, nx = layout.shape
    inside = [0 <= r["cell"][0] < ny and 0 <= r["cell"][1] < nx for r in rows]
    return {"presses": len(recorded), "with_target": answered, "after_a_target": steered, "at_the_target": at_target,
            "late": late, "on_the_board": sum(inside), "presses_found": rows}


def format_report(run: int, r: dict[str, Any]) -> list[str]:
    """The report in words a lab user reads."""
    p, rec = r["perception"], r["recording"]
    lines = [f"exploration, run {run}: following the border of {r['task_material']} "
             f"({r['border_cells']} border cells on a board of {r['cells']})",
             f"  {r['presses']} presses explored, {r['distinct_cells']} distinct cells, {r['on_border']} of them on or "
             f"within {BORDER_BAND_CM:g} cm of the border"]
    for k, (cell, nxt) in enumerate(zip(r["path"], r["next"]), start=1):
        truth = next((c for c in p["cells"] if c["cell"] == cell), None)
        seen = f"perceived {truth['perceived']}, truly {truth['truth']}" if truth else "not in the last grid"
        lines.append(f"    press {k:>2} at cell {tuple(cell)}: {seen}; next target {tuple(nxt)}; Γ {r['gamma'][k - 1]:.1f} cm")
    per = ", ".join(f"{m} {v['correct']}/{v['explored']}" for m, v in p["per_material"].items())
    lines.append(f"  materials perceived vs truth: {p['correct']} of {p['explored']} explored cells right ({per or 'none'})")
    if r["gamma"]:
        lines.append(f"  Γ (sum over the border cells of the distance to the nearest touched cell; 0 = every border cell "
                     f"touched): {r['gamma'][0]:.1f} cm after the first press, {r['gamma'][-1]:.1f} cm after the last")
    lines.append(f"  recording: {rec['presses']} whole presses in the Tekscan + Liberty files, {rec['with_target']} answered "
                 f"by a target; {rec['at_the_target']} of the {rec['after_a_target']} made after a target went to it"
                 + (f"; {rec['late']} followed a target that came too late to steer it" if rec["late"] else ""))
    if r.get("targets_missed"):
        lines.append(f"  {r['targets_missed']} target(s) published but not received here: the checks above miss them")
    tally = r.get("explorer") or {}
    if tally.get("skipped") or tally.get("short"):
        lines.append(f"  the explorer could not use {tally.get('skipped', 0)} press(es) and {tally.get('short', 0)} contact(s) "
                     f"too short to fit (its log says why); the finger pressed the same cell again")
    if r["latency_ms"]:
        lat = np.array(r["latency_ms"])
        lines.append(f"  release sample -> target: median {np.median(lat):.0f} ms, max {lat.max():.0f} ms "
                     f"(sample timestamps to arrival, one host clock)")
    return lines
