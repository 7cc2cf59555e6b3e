"""XDF both ways (importers/xdf.py): ``handle convert RUN out.xdf`` read by pyxdf equal
sample for sample, and ``handle convert rec.xdf OUTDIR`` (an XDF file as LabRecorder
writes it: LSL-clock stamps, a file datetime, a markers stream) into a handle recording."""

from __future__ import annotations

import json
from datetime import datetime, timezone

import numpy as np
import pytest

from acq_synthetic.recordings import synthesize
from formats import open_writer, validate
from formats import source_streams as ss
from formats.frames import FrameBlock
from formats.meta import SOURCE_MARKER, Event, Header
from formats.xdf import XdfStream, XdfWriter
from importers import load
from tests.support.zenoh_router import handle

pyxdf = pytest.importorskip("pyxdf")


def _lsl_recording(path, n=400):
    spec = ss.declare(ss.make_spec("lsl", "eeg", dtype="float32", channels=["Fz", "Cz", "Pz"], units="microvolts",
                                   rate_hz=250.0))
    header = Header(device="lsl", streams=[spec.name], client_id="eeg", config={ss.CONFIG_KEY: [ss.to_dict(spec)]})
    t = 1_798_000_000_123_456_789 + np.arange(n, dtype=np.int64) * 4_000_000
    values = np.random.default_rng(1).normal(0, 50, (n, 3)).astype(np.float32)
    with open_writer(path, header) as w:
        w.write_block(FrameBlock(spec.name, t, np.arange(n), values))
        w.add_event(Event(int(t[5]), SOURCE_MARKER, text="go"))
        w.add_event(Event(int(t[9]), "note", text="subject blinked"))


def test_a_run_to_xdf_is_read_by_pyxdf_sample_for_sample(tmp_path):
    run = tmp_path / "run-001"
    run.mkdir()
    synthesize("cyberglove", str(run / "glove.mcap"), seconds=2.0, client_id="glove")
    synthesize("polhemus", str(run / "tracker.xml"), seconds=1.0, client_id="tracker")
    _lsl_recording(run / "eeg.mcap")
    code, out, err = handle("convert", str(run), str(tmp_path / "out.xdf"))
    assert code == 0, err
    assert "wrote" in out and "eeg/lsl/eeg: 400 samples" in out
    streams, header = pyxdf.load_xdf(str(tmp_path / "out.xdf"), dejitter_timestamps=False)
    by_name = {s["info"]["name"][0]: s for s in streams}
    for cid, path in (("glove", "glove.mcap"), ("tracker", "tracker.xml"), ("eeg", "eeg.mcap")):
        rec = load(run / path)
        for name, s in rec.streams.items():
            x = by_name[f"{cid}/{name}"]
            assert np.array_equal(np.asarray(x["time_series"]), np.asarray(s.values).reshape(len(s), -1)), name
            assert np.abs(np.asarray(x["time_stamps"]) * 1e9 - s.t_ns).max() < 1000, name  # within 1 us
            labels = [c["label"][0] for c in x["info"]["desc"][0]["channels"][0]["channel"]]
            assert labels == list(s.spec.channels)
            assert float(x["info"]["nominal_srate"][0]) == s.spec.rate_hz
    ev = by_name["eeg/events"]
    assert [v[0] for v in ev["time_series"]] == ["go", "[note] subject blinked"]
    handle_desc = by_name["eeg/lsl/eeg"]["info"]["desc"][0]["handle"][0]
    assert handle_desc["clock"] == ["unix"] and json.loads(handle_desc["header"][0])["client_id"] == "eeg"


OFFSET_S = 0.25


def _labrecorder_file(path, t0_lsl=5123.25, rate=100.0, n=300):
    """An XDF file as LabRecorder writes it: LSL-clock stamps, clock offsets of a stream from
    another computer, and the file's datetime."""
    values = np.arange(n * 2, dtype=np.float64).reshape(n, 2) / 7
    stamps = t0_lsl + np.arange(n) / rate
    with XdfWriter(path, {"datetime": "2026-12-24T10:00:00+00:00"}) as w:
        sid = w.add_stream(XdfStream("Tracker 1", "Mocap", "double64", [{"label": "x", "unit": "mm"},
                                                                         {"label": "y", "unit": "mm"}], rate))
        w.write_numeric(sid, stamps, values)
        for t in (t0_lsl, t0_lsl + n / rate):  # the tracker's computer is 0.25 s behind the recorder's
            w.write_clock_offset(sid, t, OFFSET_S)
        mid = w.add_stream(XdfStream("Stim", "Markers", "string", [{"label": "m"}], 0.0))
        w.write_strings(mid, [t0_lsl + 0.5, t0_lsl + 1.25], ["stim on", "stim off"])
        jid = w.add_stream(XdfStream("Clicks", "Misc", "int32", [{"label": "c"}], 0.0))
        w.write_numeric(jid, np.array([t0_lsl + 0.1]), np.array([[1]], dtype=np.int32))
    return values, stamps


def test_an_xdf_file_becomes_a_handle_recording(tmp_path):
    values, stamps = _labrecorder_file(tmp_path / "lab.xdf")
    code, out, err = handle("convert", str(tmp_path / "lab.xdf"), str(tmp_path / "imported"))
    assert code == 0, err
    assert "Tracker 1: 300 samples" in out and "skipped Clicks" in out
    start = int(datetime(2026, 12, 24, 10, tzinfo=timezone.utc).timestamp() * 1e9)
    for sfx in (".mcap", ".xml"):
        path = tmp_path / "imported" / f"lab{sfx}"
        assert validate(path) == [], path
        rec = load(path)
        s = rec.streams["lsl/tracker_1"]
        assert s.spec.channels == ("x", "y") and s.spec.units == "mm" and s.spec.rate_hz == 100.0
        assert np.array_equal(s.values, values)
        # the earliest stamp in the file (the click at 0.1 s) is its datetime; the tracker's are moved by its offset
        assert np.abs(s.t_ns - start - (stamps + OFFSET_S - (stamps[0] + 0.1)) * 1e9).max() < 1000
        assert (np.diff(s.seq) == 1).all()
        marks = [(e.text, e.t_ns - start) for e in rec.events if e.kind == SOURCE_MARKER]  # their own clock: no offset
        assert [m[0] for m in marks] == ["stim on", "stim off"]
        assert abs(marks[0][1] - 400_000_000) < 1000 and abs(marks[1][1] - 1_150_000_000) < 1000
        assert rec.header.config["xdf"]["skipped"] and "Clicks" in rec.header.config["xdf"]["skipped"][0]


def test_xdf_errors_are_clear(tmp_path):
    (tmp_path / "bad.xdf").write_bytes(b"not xdf at all")
    code, out, err = handle("convert", str(tmp_path / "bad.xdf"), str(tmp_path / "o"))
    assert code == 1 and "not a readable XDF file" in err
    code, out, err = handle("convert", str(tmp_path / "nothing"), str(tmp_path / "o.xdf"))
    assert code == 1 and "no such file or folder" in err


def test_handle_xdf_back_into_handle_keeps_samples_and_unix_times(tmp_path):
    _lsl_recording(tmp_path / "eeg.mcap")
    code, out, err = handle("convert", str(tmp_path / "eeg.mcap"), str(tmp_path / "eeg.xdf"))
    assert code == 0, err
    code, out, err = handle("convert", str(tmp_path / "eeg.xdf"), str(tmp_path / "back"))
    assert code == 0, err
    a = load(tmp_path / "eeg.mcap").streams["lsl/eeg"]
    back = load(tmp_path / "back" / "eeg.mcap")
    b = back.streams["lsl/eeg_lsl_eeg"]
    assert np.array_equal(a.values, b.values) and b.spec.channels == a.spec.channels
    assert np.abs(a.t_ns - b.t_ns).max() < 1000  # handle's XDF holds Unix seconds: no datetime placement
    assert back.header.config["xdf"]["unix_minus_lsl_ns"] == 0
    assert [e.text for e in back.events] == ["go", "[note] subject blinked"]
