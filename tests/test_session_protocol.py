"""A protocol stepped through with ``handle session run`` against a real local lab: the operator
redoes one run and skips a planned one with a reason; every run's experiment metadata is in
session.json, in both files' headers and in ``importers.load_session``; notes and markers are
stamped on the coordinator clock."""

from __future__ import annotations

import json
import os
import subprocess
import sys

import pytest

from importers import load, load_session
from replay.lab import LocalLab

pytestmark = pytest.mark.slow

REPO = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))

PROTOCOL = """
[protocol]
name = "pilot"
title = "two conditions, two participants' worth of steps"
devices = ["polhemus"]
participants = ["p07"]
duration_s = 1.0

[markers]
s = "slip"

[[task]]
name = "reach"
conditions = ["near", "far"]
repetitions = 1
instructions = "Reach for the {condition} target"

[[task]]
name = "rest"
conditions = ["still"]
instructions = "Keep the hand still"
"""

# item 1 (reach near): start, then redo with a reason; attempt 2: start, keep.
# item 2 (reach far): skip with a reason.  item 3 (rest still): start, keep.
ANSWERS = ["", "r", "the participant moved too early", "", "", "s", "the far target fell over", "", ""]


@pytest.fixture(scope="module")
def lab(tmp_path_factory):
    with LocalLab(str(tmp_path_factory.mktemp("lab")), devices=("polhemus",), session="pilot-s1") as lab:
        yield lab


def test_a_protocol_stepped_through_with_redo_and_skip(lab, tmp_path):
    proto = tmp_path / "pilot.toml"
    proto.write_text(PROTOCOL)
    proc = subprocess.run([sys.executable, "-m", "acq_console.main", "session", "run", str(proto),
                           "--connect", lab.endpoint, "--at", "+0.3s"],
                          input="\n".join(ANSWERS) + "\n", capture_output=True, text=True, timeout=120,
                          env={**os.environ, "PYTHONPATH": REPO})
    print(proc.stdout)
    assert proc.returncode == 0, proc.stdout + proc.stderr
    assert "session: 2 run(s) kept, 1 redone, 0 discarded, 1 planned run(s) skipped" in proc.stdout
    assert "skipped: the far target fell over" in proc.stdout

    with open(os.path.join(lab.session_dir, "session.json")) as f:
        doc = json.load(f)
    assert doc["protocol"]["name"] == "pilot" and doc["protocol"]["markers"] == {"s": "slip"}
    runs = {r["number"]: r for r in doc["runs"]}
    assert sorted(runs) == [1, 2, 3]
    assert [runs[n]["outcome"]["outcome"] for n in (1, 2, 3)] == ["redo", "kept", "kept"]
    assert runs[1]["outcome"]["reason"] == "the participant moved too early"
    assert runs[1]["name"] == runs[2]["name"] == "p07-reach-near-1"
    assert runs[1]["experiment"]["attempt"] == 1 and runs[2]["experiment"]["attempt"] == 2
    assert {k: runs[3]["experiment"][k] for k in ("task", "condition", "participant", "repetition")} == \
        {"task": "rest", "condition": "still", "participant": "p07", "repetition": 1}
    assert doc["skipped"][0]["name"] == "p07-reach-far-1" and doc["skipped"][0]["reason"] == "the far target fell over"

    lab.collect()
    session = load_session(lab.session_dir)
    assert [r.name for r in session] == ["p07-reach-near-1", "p07-reach-near-1", "p07-rest-still-1"]
    assert [r.outcome for r in session] == ["redo", "kept", "kept"]
    assert [r.number for r in session.select(condition="near")] == [2]  # the redone attempt is left out
    assert [r.number for r in session.select(condition="near", kept_only=False)] == [1, 2]
    table = session.table()
    assert list(table["condition"]) == ["near", "near", "still"] and list(table["task"]) == ["reach", "reach", "rest"]
    for run in session:
        for path in [run["polhemus"].path, run.alternates["polhemus"]]:
            meta = load(path).header.config["experiment"]
            assert meta["condition"] == run.condition and meta["participant"] == "p07", path
            assert meta["protocol"] == "pilot" and meta["attempt"] == run.meta["attempt"]


def test_session_plan_prints_every_run(tmp_path):
    proto = tmp_path / "pilot.toml"
    proto.write_text(PROTOCOL)
    out = subprocess.run([sys.executable, "-m", "acq_console.main", "session", "plan", str(proto)],
                         capture_output=True, text=True, env={**os.environ, "PYTHONPATH": REPO}, check=True).stdout
    assert "p07-reach-near-1" in out and "p07-reach-far-1" in out and "p07-rest-still-1" in out
    assert out.strip().endswith("3 runs, 3 s of recording")
