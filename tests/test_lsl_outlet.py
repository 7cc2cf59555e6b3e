"""``handle client DEVICE --lsl-outlet`` in a loopback-only namespace: a pylsl inlet (what
LabRecorder uses) finds the device's stream with its channel labels and receives exactly
the samples the client recorded, stamped on LSL's clock at their own instants (a glove's
bytes, a tracker's poses with NaN rows)."""

from __future__ import annotations

import json
import subprocess
import sys

import numpy as np
import pytest

from formats.catalog import stream
from importers import load
from tests.support.lsl_ns import SESSION, LslLab, require_lsl_netns
from tests.support.zenoh_router import REPO

pytestmark = [pytest.mark.netns, pytest.mark.slow]

N = 300  # samples the inlet takes (3 s of the glove, 2.5 s of the tracker)
STAMP_NS = 500_000  # an LSL stamp moved back onto the client clock: the two clocks read together, twice

INLET = """
import json, sys, time
import pylsl
found = pylsl.resolve_bypred(sys.argv[1], 1, 60)
inlet = pylsl.StreamInlet(found[0], recover=False)
info = inlet.info(5)
labels = info.get_channel_labels()
values, stamps = [], []
while len(stamps) < int(sys.argv[2]):
    v, t = inlet.pull_chunk(timeout=1.0, max_samples=1000, min_samples=1)
    values += v
    stamps += t
corr = inlet.time_correction(5)
unix_minus_lsl = time.time() - pylsl.local_clock()
print(json.dumps({"name": info.name(), "type": info.type(), "format": info.channel_format(), "labels": labels,
                  "units": info.get_channel_units(), "values": values, "stamps": stamps, "corr": corr,
                  "unix_minus_lsl": unix_minus_lsl}))
"""


@pytest.fixture
def lsl_lab(tmp_path):
    require_lsl_netns()
    with LslLab(tmp_path) as lab:
        yield lab


@pytest.mark.parametrize("device, cid, name, rate", [
    ("cyberglove", "glove", "cyberglove/joints", 100.0),  # uint8 samples, sent as int16
    ("polhemus", "tracker", "polhemus/pose", 120.0),  # 8 stations x 7 float32, NaN rows for inactive ones
])
def test_lsl_outlet_streams_a_device_to_a_pylsl_inlet(lsl_lab, device, cid, name, rate):
    lab = lsl_lab
    lab.start_server()
    lab.start_device(device, cid, rate, "--lsl-outlet")
    inlet = lab.ns.popen([sys.executable, "-c", INLET, f"name='{cid} {name}'", str(N)], cwd=REPO,
                         stdout=subprocess.PIPE, stderr=subprocess.DEVNULL, text=True)
    lab.outlets.append(inlet)  # ended by pid at teardown if it hangs
    out = lab.operator("run", "start", "--name", "outlet", "--at", "+1s")
    assert out.returncode == 0, out.stdout + out.stderr
    got = json.loads(inlet.communicate(timeout=90)[0])
    out = lab.operator("run", "stop", "--at", "+0.5s")
    assert out.returncode == 0, out.stdout + out.stderr

    spec = stream(name)
    assert got["type"] == device and got["labels"] == list(spec.channels)
    assert set(got["units"]) == {spec.units}
    rec = load(next((lab.client_dir(cid) / SESSION / "run-001").glob("*.mcap")))
    s = rec.streams[name]
    # the inlet's samples, on the client clock: LSL stamp + correction + (Unix - LSL) read together
    t = np.rint((np.asarray(got["stamps"]) + got["corr"] + got["unix_minus_lsl"]) * 1e9).astype(np.int64)
    values = np.asarray(got["values"], dtype=np.float64)
    # the samples inside the run are the file's, in order, none missing
    inside = (t >= s.t_ns[0] - STAMP_NS) & (t <= s.t_ns[-1] + STAMP_NS)
    assert inside.sum() >= N // 2
    i = np.searchsorted(s.t_ns, t[inside] - STAMP_NS)
    assert (np.diff(i) == 1).all(), "samples missing or repeated"
    assert np.abs(s.t_ns[i] - t[inside]).max() <= STAMP_NS
    assert np.array_equal(values[inside], s.values[i].reshape(len(i), -1).astype(np.float64), equal_nan=True)
