"""``handle client lsl`` in a run beside a CyberGlove client, all in one loopback-only
network namespace (tests/support/lsl_ns.py): a pylsl outlet of a known signal on a clock
3 s ahead and 200 ppm fast, and a markers stream, recorded with the run's schedule; the
outlet stopped and restarted mid-run is an outage. Every sample is checked against the
outlet's truth (sample k's value and its true instant)."""

from __future__ import annotations

import json
import subprocess
import sys

import numpy as np
import pytest

from acq_synthetic.source_signal import source_block
from formats import validate
from formats.meta import DEVICE_LOST, DEVICE_RECONNECTED, SOURCE_MARKER
from importers import load, load_session
from tests.support.lsl_ns import SESSION, LslLab, epoch_now, require_lsl_netns, run_counts
from tests.support.zenoh_router import REPO, handle

pytestmark = [pytest.mark.netns, pytest.mark.slow]

RATE = 250.0
CHANNELS = 8
MARK_EVERY_S = 0.5
# The stated bound (docs/lsl.md): a sample's t_ns is within the device-clock fit's error
# bound (its records' error_ns) of its true instant, plus LSL's own transport on one
# machine (outlet push to inlet read, which no envelope can see): 1 ms.
LSL_TRANSPORT_NS = 1_000_000
MARKER_NS = 2_000_000  # a marker is mapped through the LSL clock read beside the client clock at its pull
GLOVE_PERIOD_NS = 10_000_000
START_SLACK_NS = 5_000_000


# The live view's feed (what handle live and handle console run), in the namespace: the first
# live sample of lsl/eeg, by the names its layout gives (from the client's status).
LIVE = """
import json, sys, threading
import zenoh
from acq_common import messages
from acq_common.zenoh_config import ZenohSettings
from acq_console.feed import LabFeed
from acq_console.views import named

settings = ZenohSettings(connect=[sys.argv[1]])
got, done = {}, threading.Event()

def on_samples(samples):
    for s in samples:
        if s.stream == "lsl/eeg" and not done.is_set():
            got.update(channels=list(s.spec.channels), named=named(s.stream, s.values))
            done.set()

with zenoh.open(settings.client_config(wait=False)) as z:
    feed = LabFeed(z, messages.Keys(settings.prefix), on_samples=on_samples).start()
    done.wait(60)
    feed.close()
print(json.dumps(got))
"""


@pytest.fixture
def lsl_lab(tmp_path):
    require_lsl_netns()
    with LslLab(tmp_path) as lab:
        yield lab


def _outlet_args(epoch: int, channels: int = CHANNELS) -> list[str]:
    return ["--epoch-ns", str(epoch), "--rate", f"{RATE:g}", "--channels", str(channels), "--offset-s", "3",
            "--drift-ppm", "200", "--markers", "Stim", "--marker-every", str(MARK_EVERY_S)]


def test_lsl_outlet_recorded_in_a_run_with_a_glove_with_markers_and_an_outage(lsl_lab, busy):
    lab = lsl_lab
    epoch = epoch_now()
    outlet = lab.start_outlet(*_outlet_args(epoch))
    lab.start_server()
    lab.start_glove("glove")
    lab.start_lsl_client("eeg", "name='EEG' or name='Stim'")
    live = lab.ns.popen([sys.executable, "-c", LIVE, lab.endpoint], cwd=REPO, stdout=subprocess.PIPE,
                        stderr=subprocess.DEVNULL, text=True)
    lab.outlets.append(live)  # ended by pid at teardown if it hangs
    out = lab.operator("run", "start", "--name", "lsl", "--at", "+1s")
    assert out.returncode == 0, out.stdout + out.stderr
    seen = json.loads(live.communicate(timeout=90)[0])  # the live view shows the LSL stream by its labels
    assert seen["channels"] == ["index"] + [f"C{c}" for c in range(1, CHANNELS)], seen
    k = int(seen["named"]["index"])
    assert seen["named"]["C3"] == pytest.approx(float(source_block(k, 1, CHANNELS, RATE)[0, 3]), abs=1e-4)
    lab.wait_client("eeg", lambda c: run_counts(c).get("lsl/eeg", 0) >= 2 * RATE, 30, "two seconds recorded")
    lab.stop_outlet(outlet)  # the outlet goes away mid-run ...
    lab.wait_client("eeg", lambda c: (c.get("status") or {}).get("device_state") == "lost", 20, "the outlet seen lost")
    before = run_counts(lab.client("eeg"))["lsl/eeg"]
    lab.start_outlet(*_outlet_args(epoch), log_name="outlet2.log")  # ... and comes back
    lab.wait_client("eeg", lambda c: run_counts(c).get("lsl/eeg", 0) >= before + 2 * RATE, 30, "recording again")
    out = lab.operator("run", "stop", "--at", "+0.5s")
    # the verdict: the glove complete, the LSL client incomplete by its one outage, both files clean
    assert out.returncode == 3 and out.stdout.count("closed clean") == 2, out.stdout + out.stderr
    lines = {line.split()[0]: line for line in out.stdout.splitlines() if line.split()[:1] in (["eeg"], ["glove"])}
    assert "incomplete: 1 device outage(s)" in lines["eeg"] and "complete" in lines["glove"].split(), out.stdout

    run_dir = lab.client_dir("eeg") / SESSION / "run-001"
    glove = load(next((lab.client_dir("glove") / SESSION / "run-001").glob("*.mcap")))
    # collected into the session folder like every client's files, and loaded as a session
    out = lab.operator("collect")
    assert out.returncode == 0 and "4 copied" in out.stdout, out.stdout + out.stderr
    session = load_session(lab.tmp / "server" / SESSION)
    assert session.clients == ["eeg", "glove"] and not session.problems
    assert (lab.tmp / "server" / SESSION / "run-001" / "eeg.mcap").read_bytes() == (run_dir / "eeg.mcap").read_bytes()
    assert len(session[1]["eeg"].streams["lsl/eeg"]) == len(load(run_dir / "eeg.mcap").streams["lsl/eeg"])
    for path in sorted(run_dir.iterdir()):
        assert validate(path) == [], path
        _check_lsl_file(load(path), epoch, glove)
    # the run (LSL client and glove) as one XDF file, read by pyxdf sample for sample
    code, out, err = handle("convert", str(run_dir.parent / "run-001"), str(lab.tmp / "run.xdf"))
    assert code == 0, err
    import pyxdf

    streams, _ = pyxdf.load_xdf(str(lab.tmp / "run.xdf"), dejitter_timestamps=False)
    xs = {x["info"]["name"][0]: x for x in streams}
    s = load(run_dir / "eeg.mcap").streams["lsl/eeg"]
    assert np.array_equal(np.asarray(xs["eeg/lsl/eeg"]["time_series"]), s.values)
    assert np.abs(np.asarray(xs["eeg/lsl/eeg"]["time_stamps"]) * 1e9 - s.t_ns).max() < 1000
    assert sum(v[0].startswith("m") for v in xs["eeg/events"]["time_series"]) >= 6


def _check_lsl_file(rec, epoch: int, glove) -> None:
    s = rec.streams["lsl/eeg"]
    assert s.spec.channels == ("index",) + tuple(f"C{c}" for c in range(1, CHANNELS))
    assert "microvolts" in s.spec.units and "<name>EEG</name>" in rec.header.device_info["eeg.xml"]
    k = s.values[:, 0].astype(np.int64)
    assert (s.values == source_block(0, int(k[-1]) + 1, CHANNELS, RATE)[k]).all()  # every value is the outlet's
    # time: the outlet's clock (3 s ahead, 200 ppm fast) mapped onto the client clock
    bound = max(r.error_ns for r in rec.clock if r.kind == "device")
    err = s.t_ns - (epoch + np.rint(k * 1e9 / RATE).astype(np.int64))
    assert np.abs(err).max() <= bound + LSL_TRANSPORT_NS, (err.min(), err.max(), bound)
    # the outage: lost, back, and the samples the outlet never sent in between are a gap in seq
    kinds = [e.kind for e in rec.events]
    assert DEVICE_LOST in kinds and DEVICE_RECONNECTED in kinds, kinds
    lost = next(e for e in rec.events if e.kind == DEVICE_LOST)
    assert lost.end_ns is not None and lost.end_ns > lost.t_ns
    gap = np.flatnonzero(np.diff(k) > 1)
    assert len(gap) == 1 and s.t_ns[gap[0]] <= lost.t_ns + 1 and s.t_ns[gap[0] + 1] >= lost.end_ns - 1
    assert (np.diff(k) >= 1).all()
    # markers: events at their true instants, every one sent inside the run (none during the outage)
    marks = [e for e in rec.events if e.kind == SOURCE_MARKER]
    j = np.array([int(e.text[1:]) for e in marks])
    t = np.array([e.t_ns for e in marks])
    assert len(marks) >= 6 and (np.diff(j) >= 1).all()
    assert np.abs(t - (epoch + np.rint(j * MARK_EVERY_S * 1e9).astype(np.int64))).max() <= MARKER_NS
    # aligned with the glove: both begin at the run's scheduled start, within a sample period
    g = glove.streams["cyberglove/joints"]
    assert abs(int(s.t_ns[0]) - int(g.t_ns[0])) < GLOVE_PERIOD_NS + START_SLACK_NS
    assert abs(int(s.t_ns[-1]) - int(g.t_ns[-1])) < GLOVE_PERIOD_NS + START_SLACK_NS


def test_an_outlet_back_with_another_layout_is_refused_and_the_outage_stays_open(lsl_lab):
    from formats.meta import DEVICE_REFUSED

    lab = lsl_lab
    epoch = epoch_now()
    outlet = lab.start_outlet(*_outlet_args(epoch))
    lab.start_server()
    client = lab.start_lsl_client("eeg", "name='EEG' or name='Stim'")
    out = lab.operator("run", "start", "--name", "refused", "--at", "+1s")
    assert out.returncode == 0, out.stdout + out.stderr
    lab.wait_client("eeg", lambda c: run_counts(c).get("lsl/eeg", 0) >= RATE, 30, "a second recorded")
    lab.stop_outlet(outlet)
    lab.start_outlet(*_outlet_args(epoch, channels=4), log_name="outlet2.log")
    client.wait_log("was refused", timeout=30)
    out = lab.operator("run", "stop", "--at", "+0.5s")
    assert out.returncode == 3 and "device outage" in out.stdout and "closed clean" in out.stdout, out.stdout
    assert client.p.poll() is None, client.log()[-2000:]
    for path in sorted((lab.client_dir("eeg") / SESSION / "run-001").iterdir()):
        assert validate(path) == [], path
        rec = load(path)
        kinds = [e.kind for e in rec.events]
        assert DEVICE_LOST in kinds and DEVICE_REFUSED in kinds and DEVICE_RECONNECTED not in kinds, kinds
        assert rec.streams["lsl/eeg"].spec.width == CHANNELS  # the header's layout, not the newcomer's
