"""The one-command demo: five simulated devices and two cameras, real clients and coordinator, files checked."""

import io
import os
import signal
import subprocess
import sys

import numpy as np
import psutil
import pytest

from acq_synthetic import timecode
from formats.catalog import DEFAULT_STREAMS, DEVICES, stream
from importers import load, load_session
from importers.frames import load_frames
from replay.demo import CAMERA_IDS, run_demo
from tests.support.processes import end_all, still_running

pytestmark = pytest.mark.slow

SECONDS = 3.0
REPO = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))


@pytest.fixture(scope="module")
def demo(tmp_path_factory):
    out = io.StringIO()
    result = run_demo(str(tmp_path_factory.mktemp("demo")), seconds=SECONDS, runs=2, models=False, out=out,
                      cameras=len(CAMERA_IDS))
    return result, out.getvalue()


def test_every_device_recorded_both_runs_in_both_formats(demo):
    result, _ = demo
    for run in (1, 2):
        folder = os.path.join(result.session_dir, f"run-{run:03d}")
        clients = (*DEVICES, *CAMERA_IDS)
        assert sorted(os.listdir(folder)) == sorted(f"{c}.{ext}" for c in clients for ext in ("xml", "mcap"))
        for device in DEVICES:
            xml = load(os.path.join(folder, f"{device}.xml"))
            mcap = load(os.path.join(folder, f"{device}.mcap"))
            assert xml.footer.closed == "clean" and mcap.footer.closed == "clean"
            for name in xml.header.streams:
                assert (xml.streams[name].t_ns == mcap.streams[name].t_ns).all()
                assert (xml.streams[name].values == mcap.streams[name].values).all()


def test_counts_and_rates_match_the_devices(demo):
    result, _ = demo
    assert {(r.run, r.client) for r in result.rows} == {(k, c) for k in (1, 2) for c in (*DEVICES, *CAMERA_IDS)}
    for row in result.rows:
        nominal = stream(DEFAULT_STREAMS[row.device][0]).rate_hz if row.device != "camera" else 30.0
        assert row.samples >= 0.97 * nominal * SECONDS, row
        assert row.samples <= nominal * SECONDS + 2, row
        assert abs(row.rate_hz - nominal) / nominal < 0.02, row
        assert row.parse_errors == 0, row
        assert row.offset_ms is not None and abs(row.offset_ms) < 50, row  # one machine, one clock
        assert row.closed == "clean"
        assert row.verdict == "complete", row


def test_summary_printed_with_bus_choice(demo):
    result, text = demo
    assert "Rubik cube on" in text and ("vcan0" in text)
    for client in (*DEVICES, *CAMERA_IDS):
        assert f"  {client}" in text
    assert f"cameras {', '.join(CAMERA_IDS)}: 320x240 at 30 fps, JPEG passed through, drawing the grasp world" in text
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
    assert files == {f"{c}.mcap" for c in (*DEVICES, *CAMERA_IDS)}, text
    for f in files:
        if f[:-5] in CAMERA_IDS:
            assert len(load_frames(os.path.join(runs[0], f))["camera/color"]) > 0, f
            continue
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


def test_the_demo_records_two_cameras_whose_frames_show_their_instants(demo):
    """Both cameras of each run: every frame decodes, its burned-in timecode (the simulator's true
    instant and frame number) agrees with its recorded t_ns and seq, and load_session gives them."""
    from tests.test_camera import timecode_errors_ns

    result, _ = demo
    session = load_session(result.session_dir)
    for run in session:
        assert sorted(run.cameras) == sorted(CAMERA_IDS) and not set(CAMERA_IDS) & set(run.clients)
        for cid in CAMERA_IDS:
            frames = run.cameras[cid].streams["camera/color"]
            assert len(frames) >= 0.97 * 30 * SECONDS and run.cameras[cid].footer.closed == "clean"
            err = np.abs(timecode_errors_ns(os.path.join(run.path, f"{cid}.mcap")))
            assert len(err) == len(frames)
            assert np.percentile(err, 99) < 1_000_000, (run.number, cid, np.percentile(err, [50, 99, 100]))
            picture = frames.frame_at(int(frames.t_ns[len(frames) // 2]))
            assert picture.shape == (240, 320, 3)
            assert timecode.read(picture)[1] == frames.seq[len(frames) // 2]
