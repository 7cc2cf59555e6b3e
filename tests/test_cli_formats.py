"""The formats commands (convert, inspect, validate, synth) through
``acq_console.main.main``, and once through the installed ``handle`` script."""

from __future__ import annotations

import json
import re
import shutil
import subprocess
import sys
from pathlib import Path

import numpy as np
import pandas as pd
import pyarrow.parquet as pq
import pytest

import formats
import importers
from acq_common.errors import FormatError
from acq_console.main import main
from formats.catalog import DEVICES, stream
from tests.test_importers import DAMAGE_SECONDS, garble_middle, reference, synth_file

FORMATS = ("xml", "mcap")


def run(capsys, *argv: str) -> tuple[int, str, str]:
    rc = main([str(a) for a in argv])
    out, err = capsys.readouterr()
    return rc, out, err


def usage_error(capsys, *argv: str) -> str:
    with pytest.raises(SystemExit) as info:
        main([str(a) for a in argv])
    assert info.value.code == 2
    return capsys.readouterr().err


# -- synth ------------------------------------------------------------------------
@pytest.mark.parametrize("fmt", FORMATS)
@pytest.mark.parametrize("device", DEVICES)
def test_synth_every_device(tmp_path, capsys, device, fmt):
    out = tmp_path / f"{device}.{fmt}"
    rc, stdout, _ = run(capsys, "synth", device, "--seconds", "1.5", "--out", out, "--seed", "4")
    assert rc == 0
    rec = importers.load(out)
    assert rec.device == device and rec.footer.closed == "clean"
    total = 0
    for name, s in rec.streams.items():
        assert len(s) == round(1.5 * stream(name).rate_hz)
        steps = np.diff(s.t_ns)
        assert np.all(np.abs(steps - 1e9 / stream(name).rate_hz) <= 1)
        lo, hi = stream(name).value_range
        assert np.nanmin(s.values) >= lo and np.nanmax(s.values) <= hi
        total += len(s)
    assert f"{total} samples" in stdout


def test_synth_rate_and_seed(tmp_path, capsys):
    a, b, c = tmp_path / "a.mcap", tmp_path / "b.mcap", tmp_path / "c.mcap"
    assert run(capsys, "synth", "tekscan", "--seconds", "0.5", "--out", a, "--rate", "50", "--seed", "1")[0] == 0
    assert run(capsys, "synth", "tekscan", "--seconds", "0.5", "--out", b, "--rate", "50", "--seed", "1")[0] == 0
    assert run(capsys, "synth", "tekscan", "--seconds", "0.5", "--out", c, "--rate", "50", "--seed", "2")[0] == 0
    va, vb, vc = (importers.load(p).streams["tekscan/pressure"].values for p in (a, b, c))
    assert len(va) == 25
    np.testing.assert_array_equal(va, vb)
    assert not np.array_equal(va, vc)
    assert importers.load(a).header.config["rate_hz"] == 50


def test_synth_usage_errors(tmp_path, capsys):
    assert "invalid choice" in usage_error(capsys, "synth", "toaster", "--seconds", "1", "--out", tmp_path / "x.xml")
    assert "must be a finite number > 0" in usage_error(capsys, "synth", "rubik", "--seconds", "0", "--out", tmp_path / "x.xml")
    assert "finite" in usage_error(capsys, "synth", "rubik", "--seconds", "inf", "--out", tmp_path / "x.xml")
    assert "not a number" in usage_error(capsys, "synth", "rubik", "--seconds", "1", "--rate", "fast", "--out", tmp_path / "x.xml")
    assert "suffix" in usage_error(capsys, "synth", "rubik", "--seconds", "1", "--out", tmp_path / "x.txt")
    assert "--seconds" in usage_error(capsys, "synth", "rubik", "--out", tmp_path / "x.xml")
    out = tmp_path / "x.xml"
    out.write_text("precious")
    rc, _, err = run(capsys, "synth", "rubik", "--seconds", "1", "--out", out)
    assert rc == 1 and "already exists" in err and out.read_text() == "precious"


# -- convert ----------------------------------------------------------------------
@pytest.mark.parametrize("src_fmt,dst_fmt", [("xml", "mcap"), ("mcap", "xml")])
def test_convert_between_formats(tmp_path, capsys, src_fmt, dst_fmt):
    src = synth_file(tmp_path / f"a.{src_fmt}", "sensing_can", seconds=2.0)
    dst = tmp_path / f"b.{dst_fmt}"
    rc, out, _ = run(capsys, "convert", src, dst)
    assert rc == 0 and "400 samples" in out
    a, b = importers.load(src), importers.load(dst)
    assert b.format == dst_fmt
    for name in a.streams:
        np.testing.assert_array_equal(a.streams[name].values, b.streams[name].values)
        np.testing.assert_array_equal(a.streams[name].t_ns, b.streams[name].t_ns)
    assert not list(tmp_path.glob("*.part"))


def test_convert_to_csv_one_file_pandas_reads(tmp_path, capsys):
    src = synth_file(tmp_path / "a.mcap", "polhemus", seconds=1.0)
    out = tmp_path / "tracker.csv"
    rc, stdout, _ = run(capsys, "convert", src, out)
    assert rc == 0
    assert stdout.strip() == (f"wrote {out} (csv): 480 samples in 2 stream(s) from {src} "
                              f"(metadata in {out}.meta.json)")
    assert sorted(p.name for p in tmp_path.iterdir()) == ["a.mcap", "tracker.csv", "tracker.csv.meta.json"]
    want = reference("polhemus", 1.0)
    df = pd.read_csv(out)
    assert list(df.columns[:5]) == ["stream", "t_ns", "seq", "s1.x", "s1.y"]
    pose = df[df["stream"] == "polhemus/pose"]
    np.testing.assert_array_equal(pose["t_ns"].to_numpy(), want["polhemus/pose"].t_ns)
    got = pose[list(stream("polhemus/pose").channels)].to_numpy(np.float32).reshape(-1, 8, 7)
    np.testing.assert_array_equal(got, want["polhemus/pose"].values)  # float32 written round-trippable
    meta = json.loads((tmp_path / "tracker.csv.meta.json").read_text())
    assert meta["header"]["device"] == "polhemus" and meta["footer"]["closed"] == "clean"
    assert meta["counts"] == {"polhemus/pose": 240, "polhemus/counters": 240}
    assert meta["clock"] and meta["problems"] == []


def test_convert_to_parquet_one_file_pandas_reads(tmp_path, capsys):
    src = synth_file(tmp_path / "a.xml", "tekscan", seconds=1.0)
    out = tmp_path / "grip.parquet"
    rc, stdout, _ = run(capsys, "convert", src, out)
    assert rc == 0 and stdout.startswith(f"wrote {out} (parquet): 500 samples in 1 stream(s)")
    assert out.is_file()
    df = pd.read_parquet(out)
    want = reference("tekscan", 1.0)["tekscan/pressure"]
    assert len(df) == 500 and set(df["stream"]) == {"tekscan/pressure"}
    assert df["e000"].dtype == np.uint8
    np.testing.assert_array_equal(df["t_ns"].to_numpy(), want.t_ns)
    np.testing.assert_array_equal(df[list(stream("tekscan/pressure").channels)].to_numpy(), want.values)
    meta = json.loads(pq.read_metadata(out).metadata[b"handle.meta"])
    assert meta["header"]["device"] == "tekscan" and meta["counts"] == {"tekscan/pressure": 500}


@pytest.mark.parametrize("fmt", ["csv", "parquet"])
@pytest.mark.parametrize("device", DEVICES)
def test_table_export_round_trip_through_importers_load(tmp_path, capsys, device, fmt):
    """Every device through CSV and Parquet and back: the same streams, dtypes, values,
    header, clock records and footer as the recording."""
    src = synth_file(tmp_path / "a.mcap", device, seconds=1.0)
    out = tmp_path / f"out.{fmt}"
    assert run(capsys, "convert", src, out)[0] == 0
    a, b = importers.load(src), importers.load(out)
    assert b.format == fmt and list(b.streams) == list(a.streams)
    for name, s in a.streams.items():
        t = b.streams[name]
        assert t.values.dtype == s.values.dtype and t.values.shape == s.values.shape
        np.testing.assert_array_equal(t.values, s.values)
        np.testing.assert_array_equal(t.t_ns, s.t_ns)
        np.testing.assert_array_equal(t.seq, s.seq)
    assert (b.header, b.clock, b.events, b.footer) == (a.header, a.clock, a.events, a.footer)
    frames = b.to_pandas()
    assert set(frames) == set(a.streams)


@pytest.mark.parametrize("fmt", ["csv", "parquet"])
def test_table_export_keeps_the_events(tmp_path, capsys, fmt):
    from acq_synthetic.recordings import SyntheticDevice, synth_header, write_synthetic
    from formats.meta import DEVICE_LOST, Event
    from tests.test_importers import START_NS

    header = synth_header("cyberglove")
    src = tmp_path / "a.mcap"
    lost = Event(START_NS + 200_000_000, DEVICE_LOST, end_ns=START_NS + 300_000_000, text="glove link lost",
                 detail={"reason": "timeout"})
    with formats.open_writer(src, header) as writer:
        write_synthetic(writer, SyntheticDevice(header, start_ns=START_NS), 0.5)
        writer.add_event(lost)
    assert run(capsys, "convert", src, tmp_path / f"out.{fmt}")[0] == 0
    back = importers.load(tmp_path / f"out.{fmt}")
    assert back.events == importers.load(src).events == [lost]


def test_table_import_errors(tmp_path, capsys):
    src = synth_file(tmp_path / "a.mcap", "cyberglove", seconds=0.5)
    out = tmp_path / "g.csv"
    assert run(capsys, "convert", src, out)[0] == 0
    (tmp_path / "g.csv.meta.json").unlink()
    with pytest.raises(FormatError,
                       match=r"g\.csv: its metadata file g\.csv\.meta\.json cannot be read"):
        importers.load(out)
    plain = tmp_path / "plain.parquet"
    pd.DataFrame({"stream": ["x"], "t_ns": [1], "seq": [0], "a": [1]}).to_parquet(plain)
    with pytest.raises(Exception, match="without handle-acq metadata"):
        importers.load(plain)
    rc, _, err = run(capsys, "convert", src, tmp_path / "missing" / "g.parquet")
    assert rc == 1 and "the folder" in err and "does not exist" in err and ".part" not in err


def test_convert_errors(tmp_path, capsys):
    src = synth_file(tmp_path / "a.xml", "rubik", seconds=0.2)
    assert "cannot tell the output format" in usage_error(capsys, "convert", src, tmp_path / "out.bin")
    assert "invalid choice" in usage_error(capsys, "convert", src, tmp_path / "o", "--to", "hdf5")
    rc, _, err = run(capsys, "convert", tmp_path / "missing.xml", tmp_path / "o.mcap")
    assert rc == 1 and "missing.xml: cannot open" in err
    (tmp_path / "o.mcap").write_bytes(b"keep me")
    rc, _, err = run(capsys, "convert", src, tmp_path / "o.mcap")
    assert rc == 1 and "already exists" in err
    assert (tmp_path / "o.mcap").read_bytes() == b"keep me"
    assert run(capsys, "convert", src, tmp_path / "o.mcap", "--force")[0] == 0
    assert importers.load(tmp_path / "o.mcap").format == "mcap"
    rc, _, err = run(capsys, "convert", src, src)
    assert rc == 1 and "same file" in err


@pytest.mark.parametrize("fmt", FORMATS)
def test_convert_damaged_file(tmp_path, capsys, fmt):
    src = synth_file(tmp_path / f"a.{fmt}", "tekscan", seconds=DAMAGE_SECONDS[fmt])
    total = int(DAMAGE_SECONDS[fmt] * 500)
    garble_middle(src, fmt)
    dst = tmp_path / "b.mcap" if fmt == "xml" else tmp_path / "b.xml"
    rc, _, err = run(capsys, "convert", src, dst)
    assert rc == 1
    assert str(src) in err and re.search(r" at \w+ \d+", err), err
    assert "--no-strict" in err
    assert not dst.exists() and not list(tmp_path.glob("*.part"))
    rc, _, err = run(capsys, "convert", src, dst, "--no-strict")
    assert rc == 0 and "warning" in err and "damaged part" in err
    got = importers.load(dst)  # the converted file is itself intact
    assert got.problems == []
    n = len(got.streams["tekscan/pressure"])
    assert total // 2 < n < total
    assert "skipped on conversion" in got.footer.reason


def test_convert_shows_progress_when_asked(tmp_path, capsys):
    src = synth_file(tmp_path / "a.mcap", "tekscan", seconds=2.0)
    rc, _, err = run(capsys, "convert", src, tmp_path / "b.xml", "--progress")
    assert rc == 0 and "a.mcap:" in err and re.search(r"sample(s|/s)", err), err


# -- inspect ----------------------------------------------------------------------
@pytest.mark.parametrize("fmt", FORMATS)
def test_inspect_text_and_json(tmp_path, capsys, fmt):
    src = synth_file(tmp_path / f"a.{fmt}", "polhemus", seconds=2.0)
    rc, out, _ = run(capsys, "inspect", src)
    assert rc == 0
    assert "device     polhemus" in out and "polhemus/pose" in out and "480 samples" in out
    assert "240.00 Hz" in out and "closed     clean" in out and "problems   none" in out
    rc, out, _ = run(capsys, "inspect", src, "--json")
    r = json.loads(out)
    pose = r["streams"]["polhemus/pose"]
    assert r["format"] == fmt and r["device"] == "polhemus" and r["closed"] == "clean"
    assert pose["samples"] == 480 and abs(pose["rate_hz"] - 240) < 1e-6 and pose["seq_gaps"] == 0
    assert abs(pose["duration_s"] - 479 / 240) < 1e-6
    assert [c["phase"] for c in r["clock"]] == ["prepare", "prepare", "stop", "stop"]


def test_inspect_counts_sequence_gaps(tmp_path, capsys):
    import formats
    from acq_synthetic.recordings import synth_header
    from formats.frames import FrameBlock

    header = synth_header("cyberglove")
    path = tmp_path / "gaps.mcap"
    seq = np.array([0, 1, 2, 5, 6, 10])
    with formats.open_writer(path, header) as w:
        w.write_block(FrameBlock("cyberglove/joints", 1000 + seq * 10_000_000, seq, np.ones((6, 22), np.uint8)))
    r = json.loads(run(capsys, "inspect", path, "--json")[1])
    s = r["streams"]["cyberglove/joints"]
    assert (s["samples"], s["seq_gaps"], s["missing_samples"]) == (6, 2, 5)


@pytest.mark.parametrize("fmt", FORMATS)
def test_inspect_damaged_file(tmp_path, capsys, fmt):
    src = synth_file(tmp_path / f"a.{fmt}", "tekscan", seconds=DAMAGE_SECONDS[fmt])
    total = int(DAMAGE_SECONDS[fmt] * 500)
    garble_middle(src, fmt)
    rc, out, err = run(capsys, "inspect", src)
    assert rc == 1 and out == ""
    assert str(src) in err and re.search(r" at \w+ \d+", err) and "--no-strict" in err
    rc, out, _ = run(capsys, "inspect", src, "--no-strict")
    assert rc == 0 and "damaged part(s) skipped" in out
    r = json.loads(run(capsys, "inspect", src, "--no-strict", "--json")[1])
    assert r["problems"] and total // 2 < r["streams"]["tekscan/pressure"]["samples"] < total


def test_inspect_cut_file_says_so(tmp_path, capsys):
    src = synth_file(tmp_path / "a.xml", "rubik", seconds=2.0)
    data = src.read_bytes()
    src.write_bytes(data[: len(data) * 2 // 3])
    rc, out, _ = run(capsys, "inspect", src, "--no-strict")
    assert rc == 0 and "NO FOOTER" in out


# -- validate ---------------------------------------------------------------------
@pytest.mark.parametrize("fmt", FORMATS)
def test_validate(tmp_path, capsys, fmt):
    src = synth_file(tmp_path / f"a.{fmt}", "cyberglove", seconds=2.0)
    rc, out, _ = run(capsys, "validate", src)
    assert rc == 0 and f"valid {fmt} recording" in out
    garble_middle(src, fmt)
    rc, out, err = run(capsys, "validate", src)
    assert rc == 1 and "NOT valid" in err
    assert len([line for line in err.splitlines() if line.startswith(str(src))]) >= 2


def test_validate_not_a_recording(tmp_path, capsys):
    junk = tmp_path / "x.mcap"
    junk.write_bytes(b"\x00\x01garbage")
    rc, _, err = run(capsys, "validate", junk)
    assert rc == 1 and "not an XML or MCAP recording" in err


# -- the real console script ------------------------------------------------------
def test_handle_console_script(tmp_path):
    handle = shutil.which("handle") or str(Path(sys.executable).with_name("handle"))
    assert Path(handle).exists(), "the handle script is installed with the package"
    out = tmp_path / "cube.mcap"
    done = subprocess.run([handle, "synth", "rubik", "--seconds", "1", "--out", str(out)],
                          capture_output=True, text=True, timeout=120)
    assert done.returncode == 0, done.stderr
    done = subprocess.run([handle, "inspect", str(out), "--json"], capture_output=True, text=True, timeout=120)
    assert done.returncode == 0, done.stderr
    assert json.loads(done.stdout)["streams"]["rubik/accel"]["samples"] == 100
    done = subprocess.run([handle, "convert", str(out), str(tmp_path / "x.weird")], capture_output=True,
                          text=True, timeout=120)
    assert done.returncode == 2 and "cannot tell the output format" in done.stderr
    done = subprocess.run([handle, "convert", "--help"], capture_output=True, text=True, timeout=120)
    assert done.returncode == 0 and "--no-strict" in done.stdout and "examples:" in done.stdout


def test_a_table_export_is_not_taken_for_a_recording(tmp_path, capsys):
    src = synth_file(tmp_path / "a.mcap", "cyberglove", seconds=0.5)
    assert run(capsys, "convert", src, tmp_path / "g.parquet")[0] == 0
    rc, _, err = run(capsys, "inspect", tmp_path / "g.parquet")
    assert rc == 1 and err.strip() == (f"handle inspect: error: {tmp_path / 'g.parquet'}: a parquet table exported "
                                       "from a recording, not a recording (pandas reads it; importers.load loads it back)")
