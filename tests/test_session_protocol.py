"""A protocol stepped through with ``handle session run`` against a real local lab: the operator
redoes one run and skips a planned one with a reason; every run's experiment metadata is in
session.json, in both files' headers and in ``importers.load_session``; notes and markers are
stamped on the coordinator clock."""

from __future__ import annotations

import json
import os
import select
import subprocess
import sys
import time

import pytest

from importers import load, load_session
from replay.lab import LocalLab
from replay.processes import wait_until

pytestmark = pytest.mark.slow

REPO = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))

PROTOCOL = """
[protocol]
name = "pilot"
title = "two conditions, two participants' worth of steps"
devices = ["polhemus"]
participants = ["p07"]

[markers]
s = "slip"

[[task]]
name = "reach"
conditions = ["near", "far"]
repetitions = 1
duration_s = 1.0
instructions = "Reach for the {condition} target"

[[task]]
name = "rest"
conditions = ["still"]
instructions = "Keep the hand still"
"""

# item 1 (reach near): start, then redo with a reason; attempt 2: start, keep.
# item 2 (reach far): skip with a reason.  item 3 (rest still, no duration): start; while it
# records, the marker key "s" and a note; Enter stops it; keep.
ANSWERS = ["", "r", "the participant moved too early", "", "", "s", "the far target fell over", ""]


@pytest.fixture(scope="module")
def lab(tmp_path_factory):
    with LocalLab(str(tmp_path_factory.mktemp("lab")), devices=("polhemus",), session="pilot-s1") as lab:
        yield lab


def test_a_protocol_stepped_through_with_redo_and_skip(lab, tmp_path):
    proto = tmp_path / "pilot.toml"
    proto.write_text(PROTOCOL)
    proc = subprocess.Popen([sys.executable, "-m", "acq_console.main", "session", "run", str(proto),
                             "--connect", lab.endpoint, "--at", "+0.3s"], stdin=subprocess.PIPE,
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, env={**os.environ, "PYTHONPATH": REPO})
    seen = bytearray()
    try:
        proc.stdin.write(("\n".join(ANSWERS) + "\n").encode())
        proc.stdin.flush()
        _expect(proc, seen, b"recording; Enter: stop, n TEXT: note, markers s: slip > ")
        _wait_recording(lab, 3)
        proc.stdin.write(b"s\nn the cup wobbled\n")
        proc.stdin.flush()
        _expect(proc, seen, b"  note at ")
        _wait_recording(lab, 3, more_than=_count(lab))  # samples after the note, then stop
        proc.stdin.write(b"\n\n")
        proc.stdin.close()
        rc = proc.wait(timeout=60)
        seen += proc.stdout.read()
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()
    stdout = seen.decode()
    print(stdout)
    assert rc == 0, stdout + proc.stderr.read().decode()
    assert "session: 2 run(s) kept, 1 redone, 0 discarded, 1 planned run(s) skipped" in stdout
    assert "skipped: the far target fell over" in stdout and "marker slip at " in stdout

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
    notes = runs[3]["notes"]
    assert [(n["kind"], n["text"]) for n in notes] == [("marker", "slip"), ("note", "the cup wobbled")]
    assert runs[3]["scheduled_start_ns"] < notes[0]["t_ns"] <= notes[1]["t_ns"] < runs[3]["scheduled_stop_ns"]

    lab.collect()
    session = load_session(lab.session_dir)
    assert [r.name for r in session] == ["p07-reach-near-1", "p07-reach-near-1", "p07-rest-still-1"]
    assert [r.outcome for r in session] == ["redo", "kept", "kept"]
    assert [r.number for r in session.select(condition="near")] == [2]  # the redone attempt is left out
    assert [r.number for r in session.select(condition="near", kept_only=False)] == [1, 2]
    rest = session.runs[3]
    assert [m.text for m in rest.markers] == ["slip"] and [n.text for n in rest.notes] == ["the cup wobbled"]
    assert rest.notes[0].t_ns == notes[1]["t_ns"]
    table = session.table()
    assert list(table["condition"]) == ["near", "near", "still"] and list(table["task"]) == ["reach", "reach", "rest"]
    for run in session:
        for path in [run["polhemus"].path, run.alternates["polhemus"]]:
            meta = load(path).header.config["experiment"]
            assert meta["condition"] == run.condition and meta["participant"] == "p07", path
            assert meta["protocol"] == "pilot" and meta["attempt"] == run.meta["attempt"]


def _expect(proc, seen: bytearray, text: bytes, timeout: float = 60.0) -> None:
    deadline = time.monotonic() + timeout
    fd = proc.stdout.fileno()
    while text not in seen:
        left = deadline - time.monotonic()
        assert left > 0 and select.select([fd], [], [], left)[0], f"no {text!r} in time; so far:\n{seen.decode()}"
        chunk = os.read(fd, 4096)
        assert chunk, f"handle session run ended before {text!r}:\n{seen.decode()}"
        seen += chunk


def _count(lab) -> int:
    st = lab.coordinator.status()["clients"]["polhemus"].get("status") or {}
    return sum(c["count"] for c in ((st.get("run") or {}).get("counts") or {}).values())


def _wait_recording(lab, run: int, more_than: int = 0) -> None:
    """Until the client reports samples of ``run`` written (more than ``more_than``)."""
    last: list = []

    def recording() -> bool:
        st = lab.coordinator.status()["clients"]["polhemus"].get("status") or {}
        last[:] = [st.get("state"), st.get("run"), st.get("error")]
        return (st.get("run") or {}).get("run") == run and _count(lab) > more_than + 10
    try:
        wait_until(recording, 30.0, f"samples of run {run}", poll=0.05)
    except AssertionError as exc:
        raise AssertionError(f"{exc}; the client's last status: {last}") from None


def test_session_plan_prints_every_run(tmp_path):
    proto = tmp_path / "pilot.toml"
    proto.write_text(PROTOCOL)
    out = subprocess.run([sys.executable, "-m", "acq_console.main", "session", "plan", str(proto)],
                         capture_output=True, text=True, env={**os.environ, "PYTHONPATH": REPO}, check=True).stdout
    assert "p07-reach-near-1" in out and "p07-reach-far-1" in out and "p07-rest-still-1" in out
    assert out.strip().endswith("3 runs, 2 s of recording")
    assert "until stopped" in out
