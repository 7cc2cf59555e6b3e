"""Source streams (formats/source_streams.py): a stream whose layout comes from its source
(an LSL stream) is declared once, written to both formats with its layout in the header,
and read back by a process that never saw it declared."""

from __future__ import annotations

import subprocess
import sys

import numpy as np
import pytest

from acq_common.errors import UnknownStreamError
from formats import open_writer, validate
from formats import source_streams as ss
from formats.catalog import stream
from formats.frames import FrameBlock
from formats.meta import SOURCE_MARKER, Event, Header
from formats.recording import StreamData
from tests.support.zenoh_router import REPO

READ_BACK = """
import json, sys
import numpy as np
from importers import load
rec = load(sys.argv[1])
s = rec.streams[sys.argv[2]]
print(json.dumps({"channels": list(s.spec.channels), "units": s.spec.units, "dtype": s.spec.dtype.name,
                  "n": len(s), "sum": float(np.asarray(s.values, dtype=np.float64).sum()),
                  "t0": int(s.t_ns[0]), "events": [[e.kind, e.text] for e in rec.events],
                  "exact": bool((np.asarray(s.values) == np.load(sys.argv[3])).all()),
                  "xml": rec.header.device_info.get(sys.argv[2].split("/")[1] + ".xml", "")}))
"""


def _spec(dtype: str = "float32"):
    return ss.declare(ss.make_spec("lsl", "EEG amp" if dtype == "float32" else f"EEG amp {dtype}", dtype=dtype, channels=["Fz", "Cz", "", "Cz"],
                                   units="microvolts", rate_hz=250.0))


def test_a_declared_layout_is_one_per_name():
    spec = _spec()
    assert spec.channels == ("Fz", "Cz", "ch2", "ch3")  # empty and repeated labels get their index
    assert stream("lsl/eeg_amp") is spec
    assert ss.declare(_spec()) is spec  # the same layout again: the same spec
    old_data = StreamData(spec.name, np.zeros(1, np.int64), np.zeros(1, np.int64), np.zeros((1, 4), np.float32))
    other = ss.declare(ss.make_spec("lsl", "EEG amp", dtype="float32", channels=["a"], rate_hz=250.0))
    assert stream("lsl/eeg_amp") is other  # another file's layout under the same name: the newest ...
    assert old_data.spec is spec and old_data.channels == spec.channels  # ... and what was read keeps its own
    assert ss.declare(spec) is spec
    with pytest.raises(UnknownStreamError, match="no declared layout"):
        stream("lsl/never_declared")
    with pytest.raises(UnknownStreamError, match="not recorded as samples"):
        ss.make_spec("lsl", "m", dtype="str", channels=["x"], rate_hz=0)
    assert ss.safe_signal("2nd Eye-Tracker!") == "s_2nd_eye_tracker"
    with pytest.raises(UnknownStreamError, match="only streams of a source device"):
        ss.declare(stream("cyberglove/joints"))


@pytest.mark.parametrize("dtype", ["float32", "float64"])
@pytest.mark.parametrize("suffix", [".xml", ".mcap"])
def test_a_source_stream_is_read_back_by_a_process_that_never_declared_it(tmp_path, suffix, dtype):
    spec = _spec(dtype)
    header = Header(device="lsl", streams=[spec.name], client_id="eeg",
                    device_info={f"{spec.signal}.xml": "<info><name>EEG amp</name></info>"},
                    config={ss.CONFIG_KEY: [ss.to_dict(spec)]})
    path = tmp_path / f"rec{suffix}"
    n = 500
    values = (np.arange(n * 4, dtype=dtype).reshape(n, 4) * 0.5 - 100) / 3
    t = 1_700_000_000_000_000_000 + np.arange(n, dtype=np.int64) * 4_000_000
    with open_writer(path, header) as w:
        w.write_block(FrameBlock(spec.name, t, np.arange(n), values))
        w.add_event(Event(int(t[10]), SOURCE_MARKER, text="stimulus on"))
    assert validate(path) == []
    np.save(tmp_path / "v.npy", values)
    out = subprocess.run([sys.executable, "-c", READ_BACK, str(path), spec.name, str(tmp_path / "v.npy")], capture_output=True, text=True, cwd=REPO)
    assert out.returncode == 0, out.stderr
    import json

    got = json.loads(out.stdout)
    assert got["channels"] == list(spec.channels) and got["units"] == "microvolts" and got["dtype"] == dtype
    assert got["exact"]
    assert got["n"] == n and got["sum"] == pytest.approx(float(values.astype(np.float64).sum()))
    assert got["t0"] == int(t[0])
    assert [SOURCE_MARKER, "stimulus on"] in got["events"]
    assert "<name>EEG amp</name>" in got["xml"]


def test_inspect_shows_a_long_stream_description_by_its_size(tmp_path):
    from tests.support.zenoh_router import handle

    spec = _spec()
    xml = "<info>\n" + "<channel><label>x</label></channel>\n" * 20 + "</info>"
    header = Header(device="lsl", streams=[spec.name], client_id="eeg", device_info={"eeg_amp.xml": xml},
                    config={ss.CONFIG_KEY: [ss.to_dict(spec)]})
    with open_writer(tmp_path / "r.mcap", header) as w:
        w.write_block(FrameBlock(spec.name, np.arange(3) * 4_000_000, np.arange(3), np.zeros((3, 4), np.float32)))
    code, out, err = handle("inspect", str(tmp_path / "r.mcap"))
    assert code == 0, err
    assert f"eeg_amp.xml=<{len(xml)} characters>" in out and "<label>" not in out
    assert "lsl/eeg_amp" in out and "3 samples" in out


def test_the_lsl_client_without_a_predicate_is_a_clear_error():
    # the link's required option is checked before the driver is made: no LSL starts here
    out = subprocess.run([sys.executable, "-m", "acq_console.main", "client", "lsl", "--connect", "tcp/127.0.0.1:9"],
                         capture_output=True, text=True, cwd=REPO, timeout=60)
    assert out.returncode == 2, out.stderr
    assert "the lsl client reads Lab Streaming Layer streams: give --stream" in out.stderr, out.stderr
