"""Replay round trip: demo session -> replay -> check; damaged sources stop it (or are skipped)."""

import io
import os
import shutil

import numpy as np
import psutil
import pytest

from acq_common.errors import ReplayError
from acq_console.main import main as handle
from formats.catalog import DEFAULT_STREAMS, DEVICES
from importers import load, load_session
from replay.demo import CAMERA_IDS, run_demo
from replay.session_replay import format_checks, replay_session

pytestmark = pytest.mark.slow


def _demo_session(tmp_path_factory, seconds: float) -> str:
    out = str(tmp_path_factory.mktemp("src"))
    return run_demo(out, seconds=seconds, runs=1, models=False, out=io.StringIO()).session_dir


@pytest.fixture(scope="module")
def session(tmp_path_factory):
    return _demo_session(tmp_path_factory, 10.0)


@pytest.fixture(scope="module")
def long_session(tmp_path_factory):
    # The timing check is judged at the 99th percentile, so a host stall of length S disturbs
    # its verdict once S, plus the time the backlog takes to drain, passes 1 % of the run.
    # Stalls of ~75 ms across every process (the whole 2-core host) have been seen here in
    # full test runs: 30 s keeps one of them at about 0.4 % of each stream (10 s: 1-2 %).
    return _demo_session(tmp_path_factory, 30.0)


def test_replay_reproduces_every_value_and_the_timing(long_session, tmp_path):
    session = long_session
    result = replay_session(session, str(tmp_path / "out"), speed=1.0, check=True, out=io.StringIO())
    table = format_checks(result.checks)
    assert {c.client for c in result.checks} == set(DEVICES), table
    for c in result.checks:
        assert c.original == c.replayed and c.original > 0, table
        assert c.values_equal, table
    assert result.ok, "\n".join(p for c in result.checks for p in c.problems) + "\n" + table
    assert os.path.isdir(os.path.join(result.session_dir, "run-001"))
    replayed = load_session(result.session_dir)[result.runs[-1]]
    assert replayed.verdict == "complete", replayed.verdict_reasons


def test_replay_at_speed_10_gives_every_value_in_a_tenth_of_the_time(session, tmp_path):
    # timing within 2 ms at this speed is the benchmark's to show (bench/bench_demo.py); here:
    # every sample, every value, and the recorded intervals really divided by ten
    result = replay_session(session, str(tmp_path / "out"), speed=10.0, check=True, out=io.StringIO())
    table = format_checks(result.checks)
    assert {c.client for c in result.checks} == set(DEVICES), table
    for c in result.checks:
        assert c.original == c.replayed and c.original > 0 and c.values_equal, table
    run = os.path.join(result.session_dir, "run-001")
    for device in DEVICES:
        name = DEFAULT_STREAMS[device][0]
        orig = load(os.path.join(session, "run-001", f"{device}.mcap")).streams[name].t_ns
        new = load(os.path.join(run, f"{device}.mcap")).streams[name].t_ns
        want = (orig[-1] - orig[0]) / 10
        assert abs((new[-1] - new[0]) - want) < 0.1 * want + 20e6, (device, new[-1] - new[0], want)
    # the coordinator judges the replayed run at the rate the replay delivers, ten times the recorded
    replayed = load_session(result.session_dir)[result.runs[-1]]
    assert replayed.verdict == "complete", replayed.verdict_reasons
    # Zenoh's shared memory stays off: with it, this process kept every client's 16 MB pool
    # mapped after the client had gone, and grew by ~90 MB a replay
    shm = [m.path for m in psutil.Process().memory_maps() if m.path.endswith(".zenoh")]
    assert not shm, shm


def test_a_run_of_only_the_cube_replays_whole(session, tmp_path):
    # the cube's simulator lives in its own process: the run must still last its whole schedule
    run = tmp_path / "cube" / "run-001"
    run.mkdir(parents=True)
    shutil.copy(os.path.join(session, "run-001", "rubik.mcap"), run)
    result = replay_session(str(run), str(tmp_path / "out"), check=True, out=io.StringIO())
    assert result.ok and all(c.original == c.replayed for c in result.checks), format_checks(result.checks)


def _damaged_copy(session, tmp_path, how):
    src = os.path.join(session, "run-001")
    run = tmp_path / "damaged" / "run-001"
    shutil.copytree(src, run)
    target = run / "cyberglove.mcap"
    data = target.read_bytes()
    if how == "truncate":
        target.write_bytes(data[: len(data) * 2 // 3])
    else:
        mid = len(data) // 2
        target.write_bytes(data[:mid] + b"\xde\xad\xbe\xef" * 64 + data[mid + 256:])
    return run, target


@pytest.mark.parametrize("how", ["truncate", "corrupt"])
def test_damaged_source_stops_replay_naming_the_file(session, tmp_path, how):
    run, target = _damaged_copy(session, tmp_path, how)
    with pytest.raises(ReplayError, match=f"cannot replay {target}"):
        replay_session(str(run), str(tmp_path / "out"), out=io.StringIO())
    assert not (tmp_path / "out").exists()  # nothing half-made


def test_damaged_source_is_skipped_with_a_warning_when_asked(session, tmp_path, capsys):
    run, target = _damaged_copy(session, tmp_path, "corrupt")
    code = handle(["replay", str(run), "--out", str(tmp_path / "out"), "--skip-bad"])
    out = capsys.readouterr().out
    assert code == 0, out
    assert f"skipped: {target}" in out
    # the others were replayed whole (timing is the round-trip test's subject, not this one's)
    new = os.path.join(out.split("new session: ")[1].split()[0], "run-001")
    replayed = sorted(os.listdir(new))
    assert replayed == sorted(f"{d}.{ext}" for d in DEVICES if d != "cyberglove" for ext in ("xml", "mcap"))
    for device in set(DEVICES) - {"cyberglove"}:
        original = load(os.path.join(run, f"{device}.mcap"))
        again = load(os.path.join(new, f"{device}.mcap"))
        for name, data in original.streams.items():
            assert np.array_equal(again.streams[name].values, data.values, equal_nan=True), (device, name)


def test_cli_errors(tmp_path, capsys):
    assert handle(["replay", str(tmp_path / "nothing")]) == 1
    assert "not a session or run folder" in capsys.readouterr().err
    assert handle(["replay", str(tmp_path), "--speed", "0"]) == 1
    assert "--speed must be positive" in capsys.readouterr().err


@pytest.fixture(scope="module")
def loaded_session(tmp_path_factory):
    from tests.support.load import busy_processes

    with busy_processes(2):  # recorded on a busy machine too
        return _demo_session(tmp_path_factory, 10.0)


@pytest.mark.parametrize("speed", [1, 10])
def test_replay_check_passes_on_a_busy_machine(loaded_session, tmp_path, capsys, busy, speed):
    # two processes spinning on a 2-core machine: read times scatter by milliseconds, the
    # devices' clocks do not, and the check judges those
    rc = handle(["replay", loaded_session, "--check", "--speed", str(speed), "--out", str(tmp_path / "out")])
    out = capsys.readouterr().out
    assert rc == 0 and "check: passed" in out, out
    rows = [line.split() for line in out.splitlines() if line.split()[:1] == ["1"]]
    assert {r[1] for r in rows} == set(DEVICES), out


@pytest.fixture(scope="module")
def camera_session(tmp_path_factory):
    """A demo session of the glove and the demo's two cameras."""
    out = str(tmp_path_factory.mktemp("cams"))
    return run_demo(out, seconds=4.0, runs=1, devices=("cyberglove",), models=False, out=io.StringIO(),
                    cameras=len(CAMERA_IDS)).session_dir


@pytest.mark.parametrize("speed", [1, 10])
def test_recorded_camera_frames_replay_through_the_simulated_camera(camera_session, tmp_path, speed):
    """Each camera's recorded JPEG frames are played back through the simulated camera: the camera
    client recording the replay gets the same bytes with the same frame numbers, at the recorded
    spacing (divided by the speed)."""
    result = replay_session(camera_session, str(tmp_path / "out"), speed=speed, check=True, out=io.StringIO())
    table = format_checks(result.checks)
    assert {c.client for c in result.checks} == {"cyberglove", *CAMERA_IDS}, table
    assert result.ok, "\n".join(p for c in result.checks for p in c.problems) + "\n" + table
    original = load_session(camera_session)[1]
    replayed = load_session(result.session_dir)[result.runs[-1]]
    assert replayed.verdict == "complete", replayed.verdict_reasons
    for cid in CAMERA_IDS:
        a = original.cameras[cid].streams["camera/color"]
        b = replayed.cameras[cid].streams["camera/color"]
        assert len(a) >= 100 and len(b) == len(a), (cid, len(a), len(b))
        assert np.array_equal(a.seq, b.seq), cid
        assert all(a.encoded(i).data == b.encoded(i).data for i in range(len(a))), cid
        spacing = np.diff(b.t_ns) - np.diff(a.t_ns) / speed
        assert np.percentile(np.abs(spacing), 99) < 2_000_000, (cid, np.percentile(np.abs(spacing), [50, 99, 100]))
