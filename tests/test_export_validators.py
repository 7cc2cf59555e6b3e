"""A demo session's exports pass the validators their users run (nwbinspector, the npm BIDS validator),
and the grasp model trains from an annotator's labels of that session."""

from __future__ import annotations

import io
import json
import os
import shutil
import subprocess
import sys

import numpy as np
import pytest

from replay.demo import run_demo

pytestmark = pytest.mark.slow

REPO = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
BIDS_VALIDATOR = os.path.join(REPO, ".cache", "npm", "node_modules", ".bin", "bids-validator")


def _handle(*args: str) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "acq_console.main", *args], capture_output=True, text=True,
                          env={**os.environ, "PYTHONPATH": REPO}, timeout=300)


@pytest.fixture(scope="module")
def demo_session(tmp_path_factory):
    result = run_demo(str(tmp_path_factory.mktemp("demo")), seconds=3.0, runs=2, models=False, out=io.StringIO())
    assert not result.problems, result.problems
    return result.session_dir


@pytest.fixture(scope="module")
def exported(demo_session, tmp_path_factory):
    out = tmp_path_factory.mktemp("export")
    done = _handle("session", "export", demo_session, "--nwb", str(out / "s.nwb"), "--bids", str(out / "bids"))
    assert done.returncode == 0, done.stderr
    return out, done


def test_the_nwb_export_has_no_critical_nwbinspector_finding(exported):
    nwbinspector = pytest.importorskip("nwbinspector", reason="nwbinspector is not installed (pip install nwbinspector)")
    out, done = exported
    found = list(nwbinspector.inspect_nwbfile(nwbfile_path=str(out / "s.nwb")))
    critical = [f"{m.check_function_name}: {m.message}" for m in found
                if m.importance == nwbinspector.Importance.CRITICAL]
    assert not critical, critical
    # the demo names no participant: the unknown subject is said, not hidden
    assert "the NWB subject is 'unknown'" in done.stderr and "sex and age not given" in done.stderr


def test_the_bids_export_has_no_bids_validator_error(exported):
    if not os.access(BIDS_VALIDATOR, os.X_OK) or not shutil.which("node"):
        pytest.skip("the npm bids-validator is not installed in .cache/npm (scripts/setup installs it)")
    out, _ = exported
    run = subprocess.run([BIDS_VALIDATOR, "--json", str(out / "bids")], capture_output=True, text=True, timeout=300)
    report = json.loads(run.stdout)
    errors = [(e["key"], [f["file"]["relativePath"] for f in e.get("files", []) if f.get("file")])
              for e in report["issues"]["errors"]]
    assert not errors, errors
    sidecars = [os.path.join(d, f) for d, _, fs in os.walk(out / "bids") for f in fs if f.endswith("_motion.json")]
    assert sidecars and all("HandleAcq" not in json.load(open(p)) for p in sidecars)
    provenance = json.loads((out / "bids" / "handle-acq.json").read_text())["files"]
    assert {v["client"] for v in provenance.values()} == {"polhemus", "cyberglove"}


def test_the_grasp_model_trains_from_an_annotators_labels(demo_session, tmp_path):
    def label(who: str, key: str, start: float, end: float) -> None:
        done = _handle("annotate", "add", demo_session, "--run", "1", "--annotator", who, "--key", key,
                       "--from", str(start), "--to", str(end))
        assert done.returncode == 0, done.stderr

    label("alice", "1", 0.0, 1.5)   # pinch
    label("alice", "7", 1.5, 3.0)   # no contact
    label("alice", "e", 0.0, 3.0)   # in-hand shift: not a grasp primitive, not used
    label("bob", "3", 0.0, 3.0)     # power
    recording = os.path.join(demo_session, "run-001", "tekscan.mcap")
    tables = {}
    for who in ("alice", "bob"):
        tables[who] = tmp_path / f"{who}.csv"
        done = _handle("grasp", "windows", recording, "--labels-from", who, "--out", str(tables[who]))
        assert done.returncode == 0 and f"labelled by {who}" in done.stdout, done.stderr
    assert "1 labels that are not grasp primitives not used" in _handle(
        "grasp", "windows", recording, "--labels-from", "alice", "--out", str(tmp_path / "again.csv")).stdout
    from importers import load_session

    run = load_session(demo_session).runs[1]
    spans = {lab.label: (lab.start_ns, lab.end_ns) for lab in run.labels if lab.by == "alice"}
    rows = [line.split(",") for line in tables["alice"].read_text().splitlines()[1:]]
    assert rows and {r[1] for r in rows} == {"Primitive_1", "Primitive_7"}
    for r in rows:  # every window lies wholly inside alice's label of its class
        start, end = spans[r[1]]
        assert start <= int(r[0]) and int(r[0]) + 500 * 10**6 <= end
    model = tmp_path / "grasp.json"
    done = _handle("grasp", "train", "--table", str(tables["alice"]), "--out", str(model))
    assert done.returncode == 0, done.stderr
    trained = json.loads(model.read_text())
    assert trained["classes"] == ["Primitive_1", "Primitive_7"]
    counts = np.asarray(trained["counts"])
    assert [int(counts[i, 0].sum()) for i in range(2)] == [sum(r[1] == c for r in rows) for c in trained["classes"]]
    done = _handle("grasp", "train", "--table", str(tables["bob"]), "--out", str(tmp_path / "bob.json"))
    assert done.returncode == 0 and json.loads((tmp_path / "bob.json").read_text())["classes"] == ["Primitive_3"]
    missing = _handle("grasp", "windows", recording, "--labels-from", "carol", "--out", str(tmp_path / "c.csv"))
    assert missing.returncode == 1 and "no labels by 'carol' (annotators: alice, bob)" in missing.stderr
