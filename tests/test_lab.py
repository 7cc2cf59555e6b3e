"""The local lab's processes never outlive it: killed outright (SIGKILL, no cleanup of its own),
its simulators and clients still end, and the run they were recording is closed, not lost."""

from __future__ import annotations

import glob
import os
import subprocess
import sys

import psutil
import pytest

from formats.catalog import DEFAULT_STREAMS
from importers import load
from tests.support.processes import end_all, still_running

pytestmark = pytest.mark.slow

REPO = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))

LAB = """
import sys, time
from formats.catalog import DEFAULT_STREAMS
from replay.lab import LocalLab

def counts(lab):
    out = {}
    for cid, entry in lab.coordinator.status()["clients"].items():
        st = entry.get("status") or {}
        c = (st.get("run") or {}).get("counts") or {}
        out[cid] = c.get(DEFAULT_STREAMS[st.get("device") or "tekscan"][0], {}).get("count", 0)
    return out

with LocalLab(sys.argv[1]) as lab:
    lab.coordinator.run_start(name="killed", at_s=0.5)
    deadline = time.monotonic() + 60
    while time.monotonic() < deadline and not (all(counts(lab).values()) and len(counts(lab)) == 5):
        time.sleep(0.2)
    print("recording", counts(lab), flush=True)
    time.sleep(600)
"""


def test_a_killed_lab_leaves_no_process_and_its_run_is_closed(tmp_path):
    proc = subprocess.Popen([sys.executable, "-c", LAB, str(tmp_path)], stdout=subprocess.PIPE, text=True,
                            env={**os.environ, "PYTHONPATH": REPO})
    children: list[psutil.Process] = []
    try:
        line = proc.stdout.readline()
        assert line.startswith("recording"), line
        children = psutil.Process(proc.pid).children(recursive=True)
        assert len(children) >= 9, [c.cmdline() for c in children]  # 4-5 simulator processes, 5 clients
        proc.kill()
        proc.wait()
        left = still_running(children, timeout=30)
    finally:
        end_all(proc, children)
    assert not left, f"left running after the lab was killed: {left}"
    files = glob.glob(str(tmp_path / "clients" / "*" / "*" / "run-001" / "*.mcap"))
    assert len(files) == 5, files
    for path in files:
        rec = load(path, strict=True)  # footer written: the clients closed their files
        assert rec.footer is not None and rec.footer.closed == "aborted", (path, rec.footer)
        assert len(rec.streams[DEFAULT_STREAMS[rec.device][0]]) > 0, path
