"""Round trips between the formats, and acceptance by independent tools.

XML -> MCAP -> XML -> import must give back exactly the samples that were
written (every device, and hypothesis-generated frames); every synthetic XML
validates with the real ``xmllint --schema formats/xml/recording.xsd``; every
synthetic MCAP opens in the ``mcap`` package's own reader with all messages
and a valid summary.
"""

from __future__ import annotations

import shutil
import subprocess
import tempfile
from pathlib import Path

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from hypothesis.extra import numpy as hnp

import formats
import importers
from acq_synthetic.recordings import SyntheticDevice, synth_header, write_synthetic
from formats.catalog import DEVICES, STREAMS, stream
from formats.frames import FrameBlock
from formats.meta import ClockRecord, Header
from importers.convert import convert

XSD = Path(__file__).resolve().parent.parent / "formats" / "xml" / "recording.xsd"
START_NS = 1_700_000_000_123_456_789


def synth_file(path: Path, device: str, seconds: float = 1.5, seed: int = 3) -> Path:
    header = synth_header(device, seed=seed)
    with formats.open_writer(path, header) as writer:
        write_synthetic(writer, SyntheticDevice(header, seed=seed, start_ns=START_NS), seconds)
    return path


def assert_same_recording(a, b) -> None:
    assert a.device == b.device
    assert a.header.to_dict() == b.header.to_dict()
    assert [c.to_dict() for c in a.clock] == [c.to_dict() for c in b.clock]
    assert list(a.streams) == list(b.streams)
    for name, sa in a.streams.items():
        sb = b.streams[name]
        assert sa.t_ns.dtype == sb.t_ns.dtype == np.int64
        assert sa.values.dtype == sb.values.dtype == stream(name).dtype
        np.testing.assert_array_equal(sa.t_ns, sb.t_ns, err_msg=name)
        np.testing.assert_array_equal(sa.seq, sb.seq, err_msg=name)
        np.testing.assert_array_equal(sa.values, sb.values, err_msg=name)  # NaN == NaN here
    fa, fb = a.footer.to_dict(), b.footer.to_dict()
    assert fa == fb


def chain(tmp: Path, first: Path) -> list:
    """first (XML) -> MCAP -> XML; the three recordings, imported."""
    mcap, back = tmp / "b.mcap", tmp / "c.xml"
    convert(first, mcap, "mcap")
    convert(mcap, back, "xml")
    return [importers.load(p) for p in (first, mcap, back)]


@pytest.mark.parametrize("device", DEVICES)
def test_xml_mcap_xml_round_trip_is_exact_for_every_device(tmp_path, device):
    src = synth_file(tmp_path / "a.xml", device, seconds=6.0)  # > CLOCK_PERIOD_S: run-phase clock records too
    a, b, c = chain(tmp_path, src)
    assert (a.format, b.format, c.format) == ("xml", "mcap", "xml")
    assert sum(len(s) for s in a.streams.values()) > 0
    assert any(r.phase == "run" for r in a.clock)
    assert_same_recording(a, b)
    assert_same_recording(a, c)


def test_round_trip_matches_the_signal_source(tmp_path):
    """Not only self-consistent: the imported values are the ones synthesised."""
    src = synth_file(tmp_path / "a.xml", "polhemus", seconds=1.0, seed=9)
    rec = chain(tmp_path, src)[-1]
    dev = SyntheticDevice(synth_header("polhemus", seed=9), seed=9, start_ns=START_NS)
    for name, s in rec.streams.items():
        want = dev.block(name, 0, len(s))  # polhemus signals have no noise: one block gives the same values
        assert len(s) == 240
        np.testing.assert_array_equal(s.t_ns, want.t_ns)
        np.testing.assert_array_equal(s.values, want.values)


# -- hypothesis: arbitrary frames of arbitrary streams -------------------------------
def _elements(dtype: np.dtype):
    if dtype.kind == "f":
        return st.floats(width=32, allow_nan=True, allow_infinity=True)
    info = np.iinfo(dtype)
    return st.integers(int(info.min), int(info.max))


@st.composite
def stream_blocks(draw):
    name = draw(st.sampled_from(sorted(STREAMS)))
    spec = stream(name)
    sizes = draw(st.lists(st.integers(1, 6), min_size=1, max_size=4))
    blocks = []
    next_seq = draw(st.integers(0, 2**32 - 1))
    for n in sizes:
        t = draw(hnp.arrays(np.int64, n, elements=st.integers(0, 2**62)))
        # counters count up, with gaps for drops (past 2**32: test_large_sequence_numbers_are_not_wrapped)
        steps = draw(hnp.arrays(np.int64, n, elements=st.integers(0, 1000)))
        seq = next_seq + np.cumsum(steps)
        next_seq = int(seq[-1])
        values = draw(hnp.arrays(spec.dtype, (n, *spec.shape), elements=_elements(spec.dtype)))
        blocks.append(FrameBlock(name, t, seq, values))
    return name, blocks


@settings(max_examples=30, deadline=None, suppress_health_check=[HealthCheck.too_slow, HealthCheck.data_too_large])
@given(stream_blocks())
def test_round_trip_of_generated_frames(case):
    name, blocks = case
    spec = stream(name)
    header = Header(device=spec.device, streams=[name], client_id="prop", created_ns=START_NS)
    with tempfile.TemporaryDirectory() as d:
        tmp = Path(d)
        with formats.open_writer(tmp / "a.xml", header) as w:
            w.add_clock(ClockRecord(kind="offset", t_ns=START_NS, offset_ns=-5, delay_ns=10, error_ns=5))
            for b in blocks:
                w.write_block(b)
        recs = chain(tmp, tmp / "a.xml")
    want = FrameBlock(name, np.concatenate([b.t_ns for b in blocks]), np.concatenate([b.seq for b in blocks]),
                      np.concatenate([b.values for b in blocks]))
    for rec in recs:
        s = rec.streams[name]
        np.testing.assert_array_equal(s.t_ns, want.t_ns)
        np.testing.assert_array_equal(s.seq, want.seq)
        np.testing.assert_array_equal(s.values, want.values)
        assert s.values.dtype == spec.dtype
        assert rec.clock[0].offset_ns == -5
    assert_same_recording(recs[0], recs[2])


@pytest.mark.parametrize("fmt", ["xml", "mcap"])
def test_large_sequence_numbers_are_not_wrapped(tmp_path, fmt):
    """``seq`` is int64: a counter past 2**32 counting past 2**32 must come back as written, or be refused loudly."""
    header = Header(device="cyberglove", streams=["cyberglove/joints"], created_ns=START_NS)
    seq = np.array([2**32 - 2, 2**32 - 1, 2**32, 2**32 + 5])  # a long run past the 32-bit wrap
    path = tmp_path / f"big.{fmt}"
    try:
        with formats.open_writer(path, header) as w:
            w.write_block(FrameBlock("cyberglove/joints", START_NS + seq, seq, np.ones((4, 22), np.uint8)))
    except formats.FormatError as exc:
        assert "seq" in str(exc) or "sequence" in str(exc)
        return
    np.testing.assert_array_equal(importers.load(path).streams["cyberglove/joints"].seq, seq)


@pytest.mark.parametrize("fmt", ["xml", "mcap"])
def test_read_times_travel_beside_the_instants_and_through_conversion(tmp_path, fmt):
    header = Header(device="cyberglove", streams=["cyberglove/joints"], created_ns=START_NS)
    t = START_NS + np.arange(6) * 10_000_000
    read = t + np.array([90_000, 2_500_000, 110_000, 31_000_000, 95_000, 100_000])  # late reads
    path = tmp_path / f"r.{fmt}"
    with formats.open_writer(path, header) as w:
        w.write_block(FrameBlock("cyberglove/joints", t[:4], np.arange(4), np.ones((4, 22), np.uint8), read[:4]))
        for k in (4, 5):  # the per-frame path too
            w.write(FrameBlock("cyberglove/joints", t[k:k + 1], [k], np.ones((1, 22), np.uint8), read[k:k + 1])
                    .frames().__next__())
    other = tmp_path / ("r.mcap" if fmt == "xml" else "r.xml")
    convert(str(path), str(other), "mcap" if fmt == "xml" else "xml")
    for p in (path, other):
        s = importers.load(p).streams["cyberglove/joints"]
        np.testing.assert_array_equal(s.t_ns, t)
        np.testing.assert_array_equal(s.t_read_ns, read)


def test_files_without_read_times_read_them_as_the_instants(tmp_path):
    """An XML file of an older version (no ``r`` attribute) still reads, its read time being ``t``."""
    header = Header(device="cyberglove", streams=["cyberglove/joints"], created_ns=START_NS)
    path = tmp_path / "old.xml"
    t = START_NS + np.arange(3) * 10_000_000
    with formats.open_writer(path, header) as w:
        w.write_block(FrameBlock("cyberglove/joints", t, np.arange(3), np.ones((3, 22), np.uint8), t + 5))
    data = path.read_bytes().replace(b'version="1.2"', b'version="1.0"')
    import re

    data = re.sub(rb'<sum n="\d+" crc="[0-9a-f]{8}"/>\n', b"", data)  # 1.0 had no block checksums
    path.write_bytes(re.sub(rb' r="\d+"', b"", data))
    rec = importers.load(path, strict=True)
    np.testing.assert_array_equal(rec.streams["cyberglove/joints"].t_read_ns, t)
    assert not rec.problems


# -- independent tools --------------------------------------------------------------
XMLLINT = shutil.which("xmllint")


def xmllint(path: Path) -> subprocess.CompletedProcess:
    return subprocess.run([XMLLINT, "--noout", "--schema", str(XSD), str(path)],
                          capture_output=True, text=True, timeout=120)


@pytest.mark.skipif(XMLLINT is None, reason="xmllint is not installed (scripts/setup installs it)")
@pytest.mark.parametrize("device", DEVICES)
def test_every_synthetic_xml_validates_with_xmllint(tmp_path, device):
    path = synth_file(tmp_path / f"{device}.xml", device, seconds=6.0)
    done = xmllint(path)
    assert done.returncode == 0, done.stderr
    assert "validates" in done.stderr


@pytest.mark.skipif(XMLLINT is None, reason="xmllint is not installed (scripts/setup installs it)")
def test_xmllint_check_can_fail(tmp_path):
    """The schema really constrains the file: a misnamed element is rejected."""
    path = synth_file(tmp_path / "a.xml", "cyberglove", seconds=0.2)
    text = path.read_text(encoding="utf-8")
    head, sep, tail = text.partition("<header")
    assert sep, "the recording has a <header> element"
    bad = tmp_path / "bad.xml"
    bad.write_text(head + "<heeder" + tail.replace("</header>", "</heeder>", 1), encoding="utf-8")
    assert xmllint(bad).returncode != 0


@pytest.mark.parametrize("device", DEVICES)
def test_every_synthetic_mcap_opens_in_the_mcap_reader(tmp_path, device):
    from mcap.reader import make_reader

    path = tmp_path / f"{device}.mcap"
    header = synth_header(device, seed=1)
    with formats.open_writer(path, header) as w:
        samples = write_synthetic(w, SyntheticDevice(header, seed=1, start_ns=START_NS), 3.0)
    with open(path, "rb") as f:
        reader = make_reader(f, validate_crcs=True)
        summary = reader.get_summary()
        assert summary is not None and summary.statistics is not None
        messages = list(reader.iter_messages())
        metadata = {m.name for m in reader.iter_metadata()}
        profile = reader.get_header().profile
        assert summary.chunk_indexes, "chunked"
    topics = {ch.topic for ch in summary.channels.values()}
    assert set(header.streams) <= {t.lstrip("/") for t in topics} | topics
    assert summary.statistics.message_count == len(messages) > 0
    per_stream = {n: 0 for n in header.streams}
    for _, channel, message in messages:
        per_stream[channel.topic.lstrip("/")] = per_stream.get(channel.topic.lstrip("/"), 0) + 1
        assert channel.schema_id == 0 or channel.schema_id in summary.schemas
    # every sample is a message of its stream's channel
    assert sum(per_stream[n] for n in header.streams) == samples
    assert profile is not None
    assert metadata, "header/clock metadata records"


def _decoded_values(name: str, msg) -> np.ndarray:
    """One sample's values from a message decoded by mcap_ros2 (no project code)."""
    spec = stream(name)
    if hasattr(msg, "encoding") and hasattr(msg, "data"):  # sensor_msgs/Image taxel map
        assert msg.height * msg.width == spec.width and msg.is_bigendian == 0
        return np.frombuffer(bytes(msg.data), dtype=spec.dtype.newbyteorder("<")).reshape(spec.shape)
    if hasattr(msg, "poses"):  # geometry_msgs/PoseArray, metres
        rows = [[p.position.x * 100, p.position.y * 100, p.position.z * 100,
                 p.orientation.w, p.orientation.x, p.orientation.y, p.orientation.z] for p in msg.poses]
        return np.array(rows)
    if hasattr(msg, "raw"):
        return np.frombuffer(bytes(msg.raw), dtype=spec.dtype).reshape(spec.shape)
    if hasattr(msg, "x"):  # per-face / per-panel accelerometer axes
        return np.stack([msg.x, msg.y, msg.z], axis=1)
    if hasattr(msg, "timestamp_ms"):
        return np.stack([msg.timestamp_ms, msg.frame], axis=1)
    raise AssertionError(f"{name}: no known payload in {type(msg).__name__}")


@pytest.mark.parametrize("device", DEVICES)
def test_mcap_messages_decode_with_mcap_ros2(tmp_path, device):
    """The payloads are well-formed ROS 2 messages: mcap_ros2 decodes each one to the imported sample."""
    from mcap.reader import make_reader
    from mcap_ros2.decoder import DecoderFactory

    path = tmp_path / f"{device}.mcap"
    header = synth_header(device, seed=2)
    with formats.open_writer(path, header) as w:
        write_synthetic(w, SyntheticDevice(header, seed=2, start_ns=START_NS), 0.5)
    rec = importers.load(path)
    got: dict[str, list] = {n: [] for n in header.streams}
    stamps: dict[str, list] = {n: [] for n in header.streams}
    with open(path, "rb") as f:
        for _, channel, _, msg in make_reader(f, decoder_factories=[DecoderFactory()]).iter_decoded_messages():
            name = channel.topic.lstrip("/")
            got[name].append(_decoded_values(name, msg))
            stamps[name].append(msg.header.stamp.sec * 10**9 + msg.header.stamp.nanosec)
    for name, s in rec.streams.items():
        assert len(got[name]) == len(s) > 0
        np.testing.assert_array_equal(np.array(stamps[name], dtype=np.int64), s.t_ns)
        decoded = np.stack(got[name]).reshape(s.values.shape)
        if s.values.dtype.kind == "f":
            np.testing.assert_allclose(decoded, s.values, rtol=1e-6, atol=1e-6, equal_nan=True)
        else:
            np.testing.assert_array_equal(decoded, s.values)
