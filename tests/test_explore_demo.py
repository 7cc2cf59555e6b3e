"""handle demo --scenario explore: the touch world steered by targets, the model and report behind the
demo, and the live exploration loop end to end through the simulated lab (simulators, clients, a real
router, a real ``handle explore live`` process), with the machine loaded."""

from __future__ import annotations

import io
import json
import os
import subprocess
import sys

import numpy as np
import pytest

from acq_models.exploration.demo import exploration_report, touch_model
from acq_models.softness import ContactSeries, PressFit, contact_features, fit_presses, station_positions
from acq_synthetic.scenarios import TRACKER_STREAM
from acq_synthetic.touch_world import PressPlan, TouchWorld, touch_layout
from formats.regions import TACTILE_STREAM, FingertipPad

LAYOUT = touch_layout()
PAD = FingertipPad.load()
SLOT0 = 1_000_000  # a slot number far from 0: wall-clock times as the lab's


class Targets:
    """Targets as a list the test fills: ``received()`` as the world asks for them."""

    def __init__(self) -> None:
        self.got: list[tuple[int, float, float]] = []

    def received(self):
        return list(self.got)


def slot_start(world: TouchWorld, j: int) -> float:
    return (SLOT0 + j) * world.period_s


def test_touch_world_presses_where_the_latest_target_says():
    targets = Targets()
    world = TouchWorld(seed=1, targets=targets, start=(8.5, 6.5))
    plan = world.plan
    assert world.position(SLOT0) == (8.5, 6.5)  # nothing received yet: the start
    # a target answering press SLOT0, its press ended before the pause of slot SLOT0 began
    targets.got.append((int((slot_start(world, 0) + 0.9) * 1e9), 4.5, 3.5))
    # one whose press ended after slot SLOT0 + 1's glide began: too late for press SLOT0 + 2
    targets.got.append((int((slot_start(world, 1) + plan.decide_s + 0.01) * 1e9), 0.5, 0.5))
    assert world.position(SLOT0 + 1) == (4.5, 3.5)
    assert world.position(SLOT0 + 2) == (4.5, 3.5)
    assert world.position(SLOT0 + 3) == (0.5, 0.5)
    targets.got.clear()
    assert world.position(SLOT0 + 1) == (4.5, 3.5)  # decided once, kept
    assert world.position(SLOT0 + 4) == (0.5, 0.5)  # no newer target: press where the last one went
    # the tracker: over the press at its position, held there, then gliding to the next
    t = slot_start(world, 2) + np.array([0.1, plan.press_s / 2, plan.press_s + plan.hold_s * 0.9, plan.period_s * 0.999])
    xyz = station_positions(world.block(TRACKER_STREAM, t))
    np.testing.assert_allclose(xyz[:3, :2], [[4.5, 3.5]] * 3, atol=0.02)
    np.testing.assert_allclose(xyz[3, :2], [0.5, 0.5], atol=0.02)
    assert xyz[1, 2] > xyz[0, 2]  # pressed in: +Z down
    assert world.material_at(4.5, 3.5) == LAYOUT.material_index("silicone") != world.material_at(0.5, 0.5)


def live_presses(world: TouchWorld, slots: int, rate_hz: float = 30.0, phase_s: float = 0.011) -> list[PressFit]:
    t = slot_start(world, 0) + phase_s + np.arange(0.0, slots * world.period_s, 1.0 / rate_hz)
    c_p, c_a = contact_features(PAD.take(world.block(TACTILE_STREAM, t).astype(float)), PAD.element_area_cm2)
    xyz = station_positions(world.block(TRACKER_STREAM, t))
    return fit_presses(ContactSeries(np.rint(t * 1e9).astype(np.int64), c_p, c_a, xyz))


def test_the_demo_model_tells_the_board_materials_apart_at_the_live_rate():
    model = touch_model(LAYOUT, seed=3)
    assert set(model.materials) == set(LAYOUT.materials)
    for name, at in (("silicone", (5.5, 3.5)), ("wood", (1.5, 6.5))):
        fits = live_presses(TouchWorld(seed=11, start=at), 6)
        assert len(fits) >= 5
        assert all(n >= 6 for n in (f.n_samples for f in fits))  # press phases well above the live loop's 4 samples
        assert model.classify(fits)[0] == [name] * len(fits)


def test_the_report_by_hand():
    plan = PressPlan()
    slot_ns = lambda k, at_s: int(((SLOT0 + k) * plan.period_s + at_s) * 1e9)  # noqa: E731
    # presses at (1, 2), (2, 3), (7, 9), (7, 9); the third missed the target before it, the fourth's came too late
    cells = ([1, 2], [2, 3], [7, 9], [7, 9])
    nexts = ([2, 3], [2, 4], [2, 5], [3, 5])
    targets = [{"press": k + 1, "press_cell": c, "next_cell": n, "press_end_ns": slot_ns(k, 1.1)}
               for k, (c, n) in enumerate(zip(cells, nexts))]
    arrivals = [t["press_end_ns"] + d for t, d in zip(targets, (12_000_000, 30_000_000, 700_000_000, 5_000_000))]
    grid = {"materials": ["silicone", "wood"], "map": np.full(LAYOUT.shape, -1).tolist(), "presses": np.zeros(LAYOUT.shape, int).tolist()}
    for (iy, ix), m in (((1, 2), 1), ((2, 3), 1), ((7, 9), 1)):  # (2, 3) misread: it is silicone
        grid["map"][iy][ix], grid["presses"][iy][ix] = m, 1
    recorded = [PressFit("", 0, 0, 0, 0, 0, 0, 8, slot_ns(k, 0.2), slot_ns(k, 0.5), c[1] + 0.5, c[0] + 0.5, 0.5, 100.0)
                for k, c in enumerate(cells)]
    r = exploration_report(LAYOUT, "silicone", targets, grid, recorded, arrivals, plan)
    border = np.argwhere(LAYOUT.border_cells(LAYOUT.material_index("silicone")))
    assert r["border_cells"] == len(border) == 14 and r["distinct_cells"] == 3

    def gamma(visited):
        return sum(min(np.hypot(b[0] - v[0], b[1] - v[1]) for v in visited) for b in border)

    assert r["gamma"] == pytest.approx([gamma(cells[:1]), gamma(cells[:2]), gamma(cells[:3]), gamma(cells[:3])], abs=0.01)
    assert r["perception"]["explored"] == 3 and r["perception"]["correct"] == 2
    assert r["perception"]["per_material"] == {"silicone": {"correct": 0, "explored": 1}, "wood": {"correct": 2, "explored": 2}}
    rec = r["recording"]
    # press 1 answered target 0's (2, 3); press 2 not target 1's (2, 4); target 2 came 0.7 s after its release
    assert (rec["presses"], rec["with_target"], rec["after_a_target"], rec["at_the_target"], rec["late"]) == (4, 4, 2, 1, 1)
    assert [row.get("late", False) for row in rec["presses_found"]] == [False, False, False, True]
    assert r["latency_ms"] == [12.0, 30.0, 700.0, 5.0]
    assert r["targets_missed"] == 0
    assert exploration_report(LAYOUT, "silicone", targets[:1] + targets[2:], grid, recorded, plan=plan)["targets_missed"] == 1


# --- through the simulated lab --------------------------------------------------------------------
def busy_processes(n: int = os.cpu_count() or 2) -> list[subprocess.Popen]:
    return [subprocess.Popen([sys.executable, "-c", "while True: pass"]) for _ in range(n)]


def end(procs: list[subprocess.Popen]) -> None:
    for p in procs:
        p.kill()
    for p in procs:
        p.wait()


@pytest.mark.slow
def test_the_live_loop_answers_the_presses_of_the_lab_on_a_loaded_machine(tmp_path, capsys):
    """A real ``handle explore live`` on the clients' live topics, a busy process per core alongside: each
    recorded press gets a target (its ``press_end_ns`` within the press) or is one the explorer reported it
    could not use; each press made after a target that came in time went to it. Release sample -> target times (the samples'
    own timestamps against arrival, one host clock) are printed, not asserted: see docs/exploration.md."""
    from replay.explore_lab import explore_in_lab

    load = busy_processes()
    try:
        found = explore_in_lab(str(tmp_path), seconds=12.0, runs=1, seed=5, out=io.StringIO())
    finally:
        end(load)
    (report,) = found.reports.values()
    rec, tally = report["recording"], report["explorer"]
    with capsys.disabled():
        print(f"\nrelease sample -> target (ms), loaded: {report['latency_ms']}; recorded presses {rec['presses']}, "
              f"with a target {rec['with_target']}; explorer {tally}")
    assert rec["presses"] >= 4 and tally["presses"] == report["presses"] >= rec["with_target"], (rec, tally)
    assert rec["presses"] - rec["with_target"] <= tally["skipped"] + tally["short"], (rec, tally)
    # every press after the first went where the target before it said, unless that target came too late
    assert report["targets_missed"] == 0
    assert rec["at_the_target"] == rec["after_a_target"] >= rec["presses"] - 1 - rec["late"], (rec, report["path"])
    assert all(lat > 0 for lat in report["latency_ms"])  # a target comes after the sample that completes its press


@pytest.mark.slow
def test_demo_explore_visits_the_targets_and_says_what_it_found(tmp_path):
    from replay.demo import run_demo

    text = io.StringIO()
    result = run_demo(str(tmp_path), seconds=10.0, runs=1, scenario="explore", seed=2, out=text)
    out = text.getvalue()
    (run, report), = result.exploration.items()
    rec = report["recording"]
    # closing the loop: every recorded press made after a target (in time) went where that target said
    assert rec["presses"] >= 3 and rec["after_a_target"] >= rec["presses"] - 1 - rec["late"], (rec, out)
    assert rec["at_the_target"] == rec["after_a_target"], (rec, out)
    assert all(r["asked"] == r["cell"] for r in rec["presses_found"] if "asked" in r)
    assert {tuple(r["cell"]) for r in rec["presses_found"]} <= {tuple(c) for c in report["path"]}
    perception = report["perception"]
    assert perception["explored"] == report["distinct_cells"] and perception["correct"] == perception["explored"]
    assert f"exploration, run {run}: following the border of silicone (14 border cells on a board of 80)" in out
    assert f"{report['presses']} presses explored, {report['distinct_cells']} distinct cells" in out
    assert f"materials perceived vs truth: {perception['correct']} of {perception['explored']} explored cells right" in out
    assert f"{report['gamma'][-1]:.1f} cm after the last" in out
    assert f"{rec['at_the_target']} of the {rec['after_a_target']} made after a target went to it" in out
    assert {(r.client, r.closed) for r in result.rows} == {("tekscan", "clean"), ("polhemus", "clean")}
    saved = json.loads(open(os.path.join(result.session_dir, "exploration.json")).read())
    assert saved[str(run)]["path"] == report["path"]
    assert not result.problems


def test_demo_explore_refuses_devices_without_the_pad_or_the_tracker(tmp_path):
    proc = subprocess.run([sys.executable, "-m", "acq_console.main", "demo", "--scenario", "explore", "--devices",
                           "tekscan,cyberglove", "--out", str(tmp_path / "out")], capture_output=True, text=True, timeout=60)
    assert proc.returncode == 1, proc.stdout + proc.stderr
    assert "scenario explore needs tekscan and polhemus; polhemus not among the devices" in proc.stderr
    assert not (tmp_path / "out").exists()  # refused before anything was started or written
