"""The one-command demo: five simulated devices, real clients and coordinator, files checked."""

import io
import os
import signal
import subprocess
import sys

import psutil
import pytest

from formats.catalog import DEFAULT_STREAMS, DEVICES, stream
from importers import load
from replay.demo import run_demo
from tests.support.processes import end_all, still_running

pytestmark = pytest.mark.slow

SECONDS = 3.0
REPO = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))


@pytest.fixture(scope="module")
def demo(tmp_path_factory):
    out = io.StringIO()
    result = run_demo(str(tmp_path_factory.mktemp("demo")), seconds=SECONDS, runs=2, models=False, out=out)
    return result, out.getvalue()


def test_every_device_recorded_both_runs_in_both_formats(demo):
    result, _ = demo
    for run in (1, 2):
        folder = os.path.join(result.session_dir, f"run-{run:03d}")
        assert sorted(os.listdir(folder)) == sorted(f"{d}.{ext}" for d in DEVICES for ext in ("xml", "mcap"))
        for device in DEVICES:
            xml = load(os.path.join(folder, f"{device}.xml"))
            mcap = load(os.path.join(folder, f"{device}.mcap"))
            assert xml.footer.closed == "clean" and mcap.footer.closed == "clean"
            for name in xml.header.streams:
                assert (xml.streams[name].t_ns == mcap.streams[name].t_ns).all()
                assert (xml.streams[name].values == mcap.streams[name].values).all()


def test_counts_and_rates_match_the_devices(demo):
    result, _ = demo
    assert {(r.run, r.client) for r in result.rows} == {(k, d) for k in (1, 2) for d in DEVICES}
    for row in result.rows:
        nominal = stream(DEFAULT_STREAMS[row.device][0]).rate_hz
        assert row.samples >= 0.97 * nominal * SECONDS, row
        assert row.samples <= nominal * SECONDS + 2, row
        assert abs(row.rate_hz - nominal) / nominal < 0.02, row
        assert row.parse_errors == 0, row
        assert row.offset_ms is not None and abs(row.offset_ms) < 50, row  # one machine, one clock
        assert row.closed == "clean"


def test_summary_printed_with_bus_choice(demo):
    result, text = demo
    assert "Rubik cube on" in text and ("vcan0" in text)
    for device in DEVICES:
        assert f"  {device}" in text
    assert "session folder:" in text
    assert not result.problems


@pytest.mark.parametrize("sig", [signal.SIGINT, signal.SIGTERM], ids=["ctrl-c", "sigterm"])
def test_a_stopped_demo_keeps_its_recording_and_leaves_no_process(tmp_path, sig):
    out = tmp_path / "demo"
    proc = subprocess.Popen([sys.executable, "-m", "acq_console.main", "demo", "--seconds", "60", "--runs", "1",
                             "--no-models", "--out", str(out)], stdout=subprocess.PIPE, stderr=subprocess.STDOUT,
                            text=True, env={**os.environ, "PYTHONPATH": REPO})
    lines, children = [], []
    try:
        for line in proc.stdout:  # the second progress line: some seconds are recorded
            lines.append(line)
            if sum("run 1:" in x for x in lines) == 2:
                break
        children = psutil.Process(proc.pid).children(recursive=True)
        assert len(children) >= 5, "".join(lines)
        proc.send_signal(sig)
        rest, _ = proc.communicate(timeout=90)
        left = still_running(children, timeout=20)
    finally:
        end_all(proc, children)
    text = "".join(lines) + rest
    assert "interrupted" in text, text
    assert not left, f"left running: {left}"
    runs = [os.path.join(r, d) for r, ds, _ in os.walk(out / "coordinator") for d in ds if d == "run-001"]
    assert runs, text
    files = {f for f in os.listdir(runs[0]) if f.endswith(".mcap")}
    assert files == {f"{d}.mcap" for d in DEVICES}, text
    for f in files:
        rec = load(os.path.join(runs[0], f), strict=True)
        assert len(rec.streams[DEFAULT_STREAMS[rec.device][0]]) > 0, f


def test_the_five_device_lab_under_two_busy_processes_records_every_run_complete(tmp_path):
    """The demo's softness scenario (Tekscan pad + tracker at 500/240 Hz, with the other three devices)
    with one busy process per core alongside: every client of every run complete, nothing dropped."""
    from replay.processes import BusyProcesses

    with BusyProcesses(2):
        result = run_demo(str(tmp_path), seconds=8.0, runs=2, models=False, scenario="softness", out=io.StringIO())
    assert {(r.run, r.client) for r in result.rows} == {(k, d) for k in (1, 2) for d in DEVICES}
    bad = [(r.run, r.client, r.dropped, r.verdict) for r in result.rows if r.verdict != "complete" or r.dropped]
    assert not bad, f"load average {os.getloadavg()}: {bad}"
