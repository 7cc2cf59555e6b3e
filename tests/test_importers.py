"""importers.load / importers.load_session on real files of both formats,
including truncated and corrupted ones."""

from __future__ import annotations

import re
import shutil
from pathlib import Path

import numpy as np
import pandas as pd
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

import formats
import importers
from acq_common.errors import (
    CorruptRecordingError,
    FormatError,
    HandleError,
    TruncatedRecordingError,
    UnknownFormatError,
)
from acq_synthetic.recordings import SyntheticDevice, synth_blocks, synth_header, write_synthetic
from formats.catalog import DEVICES, stream
from formats.frames import FrameBlock
from importers.summary import StreamSummary

START_NS = 1_700_000_000_000_000_000
FORMATS = ("xml", "mcap")
# long enough for several MCAP chunks (1 MiB each), so damage to one leaves others
DAMAGE_SECONDS = {"xml": 4.0, "mcap": 16.0}
POSITION = re.compile(r" at (byte|line|offset|record) (\d+)")


def synth_file(path: Path, device: str, seconds: float = 2.0, seed: int = 0, **ids) -> Path:
    header = synth_header(device, seed=seed, **ids)
    with formats.open_writer(path, header) as writer:
        write_synthetic(writer, SyntheticDevice(header, seed=seed, start_ns=START_NS), seconds)
    return path


def reference(device: str, seconds: float, seed: int = 0) -> dict[str, FrameBlock]:
    """What the synthetic file holds, computed without any file (same blocks as ``synth_file``:
    the signal noise is drawn per block)."""
    header = synth_header(device, seed=seed)
    parts: dict[str, list] = {n: [] for n in header.streams}
    for item in synth_blocks(SyntheticDevice(header, seed=seed, start_ns=START_NS), seconds):
        if isinstance(item, FrameBlock):
            parts[item.stream].append(item)
    return {n: FrameBlock(n, np.concatenate([b.t_ns for b in bs]), np.concatenate([b.seq for b in bs]),
                          np.concatenate([b.values for b in bs])) for n, bs in parts.items()}


def middle_chunk_offset(path: Path) -> int:
    """Byte offset of the middle of the file's middle chunk."""
    from mcap.reader import make_reader

    with open(path, "rb") as f:
        chunks = sorted(make_reader(f).get_summary().chunk_indexes, key=lambda c: c.chunk_start_offset)
    c = chunks[len(chunks) // 2]
    return c.chunk_start_offset + c.chunk_length // 2


def garble_middle(path: Path, fmt: str) -> int:
    """Damage ``path`` in the middle; returns the byte offset of the damage."""
    data = bytearray(path.read_bytes())
    mid = len(data) // 2
    if fmt == "xml":
        mid = data.index(b"\n", mid) + 1  # a line of garbage between two lines of samples ...
        junk = b"<s t=\"12\x00zz garbage &&& <<>\n"
        data[mid:mid] = junk
        hit = mid + len(junk) + 40  # ... and the next sample's line mangled
        data[hit:hit + 12] = b"\xff&<zz\x00 \"/>q"
    else:  # overwrite part of the middle chunk (found with the mcap package's own reader)
        mid = middle_chunk_offset(path)
        data[mid:mid + 64] = b"\xde\xad\xbe\xef" * 16
    path.write_bytes(bytes(data))
    return mid


# -- load -------------------------------------------------------------------------
@pytest.mark.parametrize("fmt", FORMATS)
@pytest.mark.parametrize("device", DEVICES)
def test_load_gives_catalog_arrays(tmp_path, fmt, device):
    path = synth_file(tmp_path / f"r.{fmt}", device, seconds=1.0)
    rec = importers.load(path)
    assert rec.device == device and rec.format == fmt
    assert set(rec.meta) == {"header", "clock", "events", "footer"}
    assert rec.meta["footer"].closed == "clean"
    assert [c.phase for c in rec.meta["clock"]][0] == "prepare"
    want = reference(device, 1.0)
    assert list(rec.streams) == list(want)
    for name, s in rec.streams.items():
        spec = stream(name)
        assert s.t_ns.dtype == np.int64
        assert s.values.dtype == spec.dtype and s.values.shape == (len(want[name]), *spec.shape)
        assert s.channels == spec.channels
        np.testing.assert_array_equal(s.t_ns, want[name].t_ns)
        np.testing.assert_array_equal(s.values, want[name].values)
        assert rec.meta["footer"].streams[name].count == len(s)
    assert rec.problems == []


def test_to_pandas_has_time_seq_and_channel_columns(tmp_path):
    rec = importers.load(synth_file(tmp_path / "r.mcap", "rubik", seconds=0.5))
    frames = rec.to_pandas()
    assert set(frames) == {"rubik/taxels", "rubik/accel"}
    df = frames["rubik/taxels"]
    assert isinstance(df, pd.DataFrame)
    assert list(df.columns[:3]) == ["t_ns", "seq", "green.t0"] and len(df.columns) == 2 + 54
    assert len(df) == 50
    np.testing.assert_array_equal(df["white.t4"].to_numpy(), rec.streams["rubik/taxels"].values[:, 1, 4])


@pytest.mark.parametrize("fmt", FORMATS)
def test_format_is_detected_by_content_not_suffix(tmp_path, fmt):
    path = synth_file(tmp_path / f"r.{fmt}", "cyberglove", seconds=0.3)
    other = "mcap" if fmt == "xml" else "xml"
    disguised = tmp_path / f"looks-like.{other}"
    shutil.copy(path, disguised)
    rec = importers.load(disguised)
    assert rec.format == fmt
    assert len(rec.streams["cyberglove/joints"]) == 30


def test_not_a_recording_is_a_clear_error(tmp_path):
    junk = tmp_path / "notes.xml"
    junk.write_text("hello, not a recording\n")
    with pytest.raises(UnknownFormatError, match=r"notes\.xml: not an XML or MCAP recording"):
        importers.load(junk)
    (tmp_path / "empty.mcap").write_bytes(b"")
    with pytest.raises(UnknownFormatError, match="empty"):
        importers.load(tmp_path / "empty.mcap")
    with pytest.raises(FormatError, match="cannot open"):
        importers.load(tmp_path / "missing.mcap")
    with pytest.raises(FormatError, match="load_session"):
        importers.load(tmp_path)


# -- damage ---------------------------------------------------------------------
@pytest.mark.parametrize("fmt", FORMATS)
def test_garbage_in_the_middle_strict_names_file_and_position(tmp_path, fmt):
    path = synth_file(tmp_path / f"glove.{fmt}", "tekscan", seconds=DAMAGE_SECONDS[fmt])
    where = garble_middle(path, fmt)
    with pytest.raises(CorruptRecordingError) as info:
        importers.load(path)
    msg = str(info.value)
    assert str(path) in msg
    m = POSITION.search(msg)
    assert m, msg
    assert info.value.path == str(path) and info.value.position is not None
    if m.group(1) == "line":
        line = path.read_bytes()[:where].count(b"\n") + 1
        assert abs(int(m.group(2)) - line) <= 1, (msg, line)
    else:
        assert int(m.group(2)) <= where + 64, (msg, where)


@pytest.mark.parametrize("fmt", FORMATS)
def test_garbage_in_the_middle_non_strict_recovers_around_it(tmp_path, fmt):
    seconds = DAMAGE_SECONDS[fmt]
    path = synth_file(tmp_path / f"glove.{fmt}", "tekscan", seconds=seconds)
    garble_middle(path, fmt)
    rec = importers.load(path, strict=False)
    s = rec.streams["tekscan/pressure"]
    want = reference("tekscan", seconds)["tekscan/pressure"]
    assert rec.problems, "the damage is reported"
    assert any(str(path) in p or re.search(r"(byte|line) \d+", p) for p in rec.problems), rec.problems
    n = len(want)
    assert 0.5 * n < len(s) < n  # something was lost, most survived
    # survivors are exact samples of the original, from before and after the damage
    idx = s.seq
    np.testing.assert_array_equal(s.t_ns, want.t_ns[idx])
    np.testing.assert_array_equal(s.values, want.values[idx])
    assert idx.min() == 0 and idx.max() == n - 1
    assert rec.footer is not None and rec.footer.streams["tekscan/pressure"].count == n


@pytest.mark.parametrize("fmt", FORMATS)
@pytest.mark.parametrize("keep", [0.97, 0.6, 0.25])
def test_truncated_file(tmp_path, fmt, keep):
    seconds = {"xml": 4.0, "mcap": 30.0}[fmt]  # several MCAP chunks
    path = synth_file(tmp_path / f"cut.{fmt}", "polhemus", seconds=seconds)
    data = path.read_bytes()
    path.write_bytes(data[: int(len(data) * keep)])
    with pytest.raises(CorruptRecordingError) as info:  # truncation is a kind of corruption
        importers.load(path)
    assert str(path) in str(info.value)
    assert isinstance(info.value, TruncatedRecordingError), str(info.value)
    rec = importers.load(path, strict=False)
    assert rec.footer is None
    assert rec.problems
    want = reference("polhemus", seconds)
    for name, s in rec.streams.items():
        # what survives of a cut file is a prefix of what was written
        np.testing.assert_array_equal(s.seq, np.arange(len(s)))
        np.testing.assert_array_equal(s.t_ns, want[name].t_ns[: len(s)])
        np.testing.assert_array_equal(s.values, want[name].values[: len(s)])
    total = sum(len(s) for s in rec.streams.values())
    assert total <= sum(len(b) for b in want.values())  # a cut in the MCAP summary loses no sample
    if keep > 0.5:
        assert total > 0


# -- sessions -------------------------------------------------------------------
def make_session(root: Path) -> Path:
    session = root / "S001"
    for run in (1, 2):
        d = session / f"run-{run:03d}"
        d.mkdir(parents=True)
        synth_file(d / "glove.xml", "cyberglove", seconds=0.5, seed=run, session_id="S001", run_id=str(run))
        synth_file(d / "glove.mcap", "cyberglove", seconds=0.5, seed=run, session_id="S001", run_id=str(run))
        synth_file(d / "tracker.mcap", "polhemus", seconds=0.5, seed=run)
        (d / "SHA256SUMS").write_text("not a recording\n")
    synth_file(session / "run-002" / "cube.xml", "rubik", seconds=0.5)
    (session / "notes").mkdir()
    return session


def test_load_session_runs_clients_and_format_preference(tmp_path):
    session = importers.load_session(make_session(tmp_path))
    assert session.name == "S001" and len(session) == 2
    assert [r.number for r in session] == [1, 2]
    assert session.clients == ["cube", "glove", "tracker"]
    assert sorted(session[1].clients) == ["glove", "tracker"]
    glove = session[1]["glove"]
    assert glove.format == "mcap" and glove.path.endswith("glove.mcap")
    assert session[1].alternates == {"glove": str(tmp_path / "S001" / "run-001" / "glove.xml")}
    assert session[2]["cube"].format == "xml" and session[2]["cube"].device == "rubik"
    assert glove.header.run_id == "1"
    assert [(r, c) for r, c, _ in session.recordings()] == [
        (1, "glove"), (1, "tracker"), (2, "cube"), (2, "glove"), (2, "tracker")]
    summary = session.summary()
    assert len(summary) == (1 + 2) + (2 + 1 + 2)  # streams per recording: run 1, run 2
    assert set(summary["samples"]) == {50, 120}
    xml = importers.load_session(tmp_path / "S001", prefer="xml")
    assert xml[1]["glove"].format == "xml"
    np.testing.assert_array_equal(xml[1]["glove"].streams["cyberglove/joints"].values,
                                  glove.streams["cyberglove/joints"].values)
    assert "S001" in repr(session)
    with pytest.raises(KeyError, match="no run 7"):
        session[7]
    with pytest.raises(KeyError, match="no client 'nope'"):
        session[1]["nope"]


def test_load_session_damaged_file_strict_and_not(tmp_path):
    root = make_session(tmp_path)
    bad = root / "run-002" / "cube.xml"
    data = bad.read_bytes()
    bad.write_bytes(data[: len(data) // 2])
    with pytest.raises(TruncatedRecordingError, match=re.escape(str(bad))):
        importers.load_session(root)
    session = importers.load_session(root, strict=False)
    assert session[2]["cube"].footer is None
    assert session.problems and all(p.startswith("run-002/cube: ") for p in session.problems)


def test_load_session_errors(tmp_path):
    with pytest.raises(FormatError, match="no such folder"):
        importers.load_session(tmp_path / "absent")
    (tmp_path / "empty").mkdir()
    with pytest.raises(FormatError, match="no run-<NNN> folders"):
        importers.load_session(tmp_path / "empty")
    with pytest.raises(ValueError, match="prefer"):
        importers.load_session(tmp_path / "empty", prefer="csv")
    assert issubclass(FormatError, HandleError)


# -- inspect statistics -----------------------------------------------------------
@settings(max_examples=200, deadline=None)
@given(st.lists(st.integers(-3, 40), min_size=1, max_size=60), st.lists(st.integers(1, 60), max_size=8),
       st.lists(st.integers(-5, 5), min_size=60, max_size=60))
def test_stream_summary_does_not_depend_on_block_boundaries(steps, cuts, jitter):
    seq = np.cumsum(steps)
    t = seq * 10 + np.array(jitter[: len(seq)])
    one = StreamSummary("cyberglove/joints")
    one.add(t, seq)
    parts = StreamSummary("cyberglove/joints")
    edges = sorted({0, len(seq), *(c for c in cuts if c < len(seq))})
    for a, b in zip(edges, edges[1:]):
        parts.add(t[a:b], seq[a:b])
    d = np.diff(seq)
    want = (len(seq), int((d > 1).sum()), int((d[d > 1] - 1).sum()), int((np.diff(t) < 0).sum()))
    for s in (one, parts):
        assert (s.samples, s.seq_gaps, s.missing, s.backwards) == want
        assert (s.first_t_ns, s.last_t_ns) == (int(t[0]), int(t[-1]))
