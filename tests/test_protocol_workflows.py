"""The lab workflows of docs/models.md, verbatim, on sessions recorded by ``handle demo --protocol``.

Grasp: "record five runs per primitive, `grasp windows` each with `--label Pk`, `grasp train` on
all tables; then `grasp infer` on new recordings" (the protocol's held-out test runs, also scored
with `grasp eval`). Softness: "ten presses on each of three reference materials, one `softness
fit` per material, `softness train` on all tables, `softness loo` for the confusion table, then
`softness map` on the exploration of an unknown object". Which run is which comes only from the
protocol's metadata (`handle session table --condition ... --paths`). `pytest -s` prints the
accuracies.
"""

from __future__ import annotations

import glob
import json
import os
import subprocess
import sys

import numpy as np
import pytest

pytestmark = [pytest.mark.slow, pytest.mark.timeout(900)]

REPO = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))


def handle(*args: str, cwd: str | None = None) -> str:
    proc = subprocess.run([sys.executable, "-m", "acq_console.main", *args], capture_output=True, text=True,
                          cwd=cwd, env={**os.environ, "PYTHONPATH": REPO}, timeout=600)
    assert proc.returncode == 0, f"handle {' '.join(args)}:\n{proc.stdout}\n{proc.stderr}"
    return proc.stdout


def session_of(out_dir: str) -> str:
    (folder,) = [os.path.dirname(p) for p in glob.glob(os.path.join(out_dir, "coordinator", "*", "session.json"))
                 if glob.glob(os.path.join(os.path.dirname(p), "run-*"))]
    return folder


def runs_of(session: str, task: str, condition: str) -> list[str]:
    return handle("session", "table", session, "--task", task, "--condition", condition, "--paths").split()


def test_grasp_primitive_workflow_on_a_protocol_demo(tmp_path):
    out = handle("demo", "--protocol", "grasp-primitives", "--seconds", "2", "--out", str(tmp_path / "demo"))
    assert "session: 42 run(s) kept" in out, out
    session = session_of(str(tmp_path / "demo"))
    tables = []
    for k in range(1, 8):
        runs = runs_of(session, "train", f"P{k}")
        assert len(runs) == 5  # five runs per primitive
        for run in runs:
            table = str(tmp_path / f"train-{os.path.basename(run)}.csv")
            handle("grasp", "windows", os.path.join(run, "tekscan.mcap"), "--label", f"P{k}", "--out", table)
            tables.append(table)
    handle("grasp", "train", "--table", *tables, "--out", str(tmp_path / "grasp.json"))
    correct = total = 0
    for k in range(1, 8):
        (run,) = runs_of(session, "test", f"P{k}")
        infer = json.loads(handle("grasp", "infer", "--model", str(tmp_path / "grasp.json"),
                                  os.path.join(run, "tekscan.mcap"), "--json"))
        maps = [w["map"] for w in infer["windows"]]
        table = str(tmp_path / f"test-{os.path.basename(run)}.csv")
        handle("grasp", "windows", os.path.join(run, "tekscan.mcap"), "--label", f"P{k}", "--out", table)
        ev = json.loads(handle("grasp", "eval", "--model", str(tmp_path / "grasp.json"), "--table", table, "--json"))
        n = int(np.sum(ev["confusion"]))
        correct += round(ev["accuracy"] * n)
        total += n
        assert len(maps) == n and n >= 1
        print(f"  test run P{k}: {maps.count(f'Primitive_{k}')}/{len(maps)} windows recognised")
    accuracy = correct / total
    assert total >= 14  # 2-s runs: about 4 windows of 500 ms each (fewer when a loaded host drops samples)
    print(f"grasp primitives, held-out test runs: accuracy {accuracy:.3f} ({correct}/{total} windows)")
    assert accuracy >= 0.8


def test_softness_workflow_on_protocol_demos(tmp_path):
    out = handle("demo", "--protocol", "softness-reference", "--out", str(tmp_path / "reference"))
    assert "session: 3 run(s) kept" in out, out
    ref = session_of(str(tmp_path / "reference"))
    tables = []
    for material in ("soft", "medium", "hard"):
        table = str(tmp_path / f"{material}.csv")
        fit = handle("softness", "fit", *runs_of(ref, "reference", material), "--material", material, "--out", table)
        tables.append(table)
        print(f"  {fit.strip()}")
        assert sum(1 for _ in open(table)) - 1 >= 8  # about ten presses per material
    handle("softness", "train", "--params", *tables, "--out", str(tmp_path / "softness.json"))
    loo = json.loads(handle("softness", "loo", "--params", *tables, "--json"))
    print(f"softness reference, leave-one-out: accuracy {loo['accuracy']:.3f} over {len(loo['true'])} presses")
    assert loo["accuracy"] >= 0.9

    out = handle("demo", "--protocol", "softness-object", "--out", str(tmp_path / "object"))
    assert "session: 2 run(s) kept" in out, out
    obj = session_of(str(tmp_path / "object"))
    handle("softness", "map", "--model", str(tmp_path / "softness.json"), *runs_of(obj, "explore", "soft-hard"),
           "--out", str(tmp_path / "map"))
    grid = json.load(open(tmp_path / "map" / "grid.json"))
    mapped = np.load(tmp_path / "map" / "map.npy")
    presses = np.load(tmp_path / "map" / "presses.npy")
    xs = grid["x0_cm"] + (np.arange(mapped.shape[1]) + 0.5) * grid["cell_cm"]
    truth = np.where(xs < 24.0, grid["materials"].index("soft"), grid["materials"].index("hard"))
    explored = presses > 0
    right = int(np.sum((mapped == truth[None, :]) & explored))
    print(f"softness object map: {right}/{int(explored.sum())} explored cells right")
    assert explored.sum() >= 8 and right / explored.sum() >= 0.9
