"""MCAP recordings: round trips, independent readers, truncation, corruption, a killed writer."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import textwrap
import time
from pathlib import Path

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from hypothesis.extra import numpy as hnp

from acq_common.errors import CorruptRecordingError, FormatError, TruncatedRecordingError
from acq_synthetic.signals import SignalSource, sample_times
from formats import open_reader
from formats.catalog import DEVICES, STREAMS, device_streams, stream
from formats.frames import FrameBlock
from formats.mcap.messages import META_CLOCK, META_FOOTER, META_HEADER
from formats.mcap.reader import McapReader
from formats.mcap.ros2_messages import LAYOUTS
from formats.mcap.validate import validate
from formats.mcap.writer import McapWriter
from formats.meta import ClockRecord, Header

REPO = Path(__file__).resolve().parents[1]
T0 = 1_765_000_000_000_000_000  # a Unix time in ns (Dec 2025)


# -- helpers -----------------------------------------------------------------
def synth(name: str, n: int, *, start: int = 0, seed: int = 0) -> FrameBlock:
    """``n`` realistic samples of stream ``name`` from sample index ``start``."""
    spec = STREAMS[name]
    t = sample_times(spec.rate_hz, start, n)
    values = SignalSource(spec.device, seed=seed).block(name, t)
    if name == "polhemus/pose":
        values[:, 5:, :] = np.nan  # stations 6..8 inactive
    return FrameBlock(name, T0 + np.rint(t * 1e9).astype(np.int64), np.arange(start, start + n), values)


def header_for(streams: list[str], **kw) -> Header:
    return Header(device=STREAMS[streams[0]].device, streams=streams, session_id="s1", run_id="r1", **kw)


def write_file(path, blocks: list[FrameBlock], *, piece: int = 97, clocks: int = 2, **opts) -> Header:
    """Write ``blocks`` interleaved in pieces of ``piece`` samples, with clock records between."""
    names = list(dict.fromkeys(b.stream for b in blocks))
    header = header_for(names, device_info={"serial": "X1"}, config={"rate": 100})
    with McapWriter(path, header, **opts) as w:
        longest = max(len(b) for b in blocks)
        for i in range(0, longest, piece):
            for b in blocks:
                if i < len(b):
                    w.write_block(FrameBlock(b.stream, b.t_ns[i : i + piece], b.seq[i : i + piece], b.values[i : i + piece]))
            if clocks and i // piece < clocks:
                w.add_clock(ClockRecord(kind="offset", t_ns=T0 + i, offset_ns=1000 + i, delay_ns=50, error_ns=25))
    return header


def assert_same(data, block: FrameBlock) -> None:
    np.testing.assert_array_equal(data.t_ns, block.t_ns)
    np.testing.assert_array_equal(data.seq, block.seq)
    assert data.values.dtype == block.values.dtype
    np.testing.assert_array_equal(data.values, block.values)  # NaN == NaN here


def mcap_summary(path):
    from mcap.reader import make_reader

    with open(path, "rb") as f:
        return make_reader(f).get_summary()


# -- round trips -------------------------------------------------------------
@pytest.mark.parametrize("name", list(STREAMS))
def test_round_trip_every_stream(tmp_path, name):
    block = synth(name, 1500)
    path = tmp_path / "r.mcap"
    header = write_file(path, [block], chunk_size=16_000)
    assert validate(path) == []
    with McapReader(path) as r:
        assert r.header == header
        rec = r.load()
    assert rec.problems == []
    assert_same(rec.streams[name], block)
    assert [c.offset_ns for c in rec.clock] == [1000, 1097]
    assert rec.footer.closed == "clean"
    assert rec.footer.streams[name].count == 1500
    assert rec.footer.streams[name].last_t_ns == int(block.t_ns[-1])
    assert len(mcap_summary(path).chunk_indexes) > 1


@pytest.mark.parametrize("device", DEVICES)
def test_round_trip_every_device_blocks_in_file_order(tmp_path, device):
    blocks = [synth(s.name, 700, seed=3) for s in device_streams(device)]
    path = tmp_path / "d.mcap"
    write_file(path, blocks, piece=1 if device == "cyberglove" else 50, chunk_size=8000)
    rec = open_reader(path).load()
    assert rec.format == "mcap"
    for b in blocks:
        assert_same(rec.streams[b.stream], b)
    with McapReader(path) as r:
        streamed = {}
        for blk in r.blocks():
            streamed.setdefault(blk.stream, []).append(blk)
    for b in blocks:
        assert sum(len(x) for x in streamed[b.stream]) == len(b)


def _frames_strategy():
    @st.composite
    def frames(draw):
        name = draw(st.sampled_from(sorted(STREAMS)))
        spec = STREAMS[name]
        n = draw(st.integers(1, 40))
        if spec.dtype.kind == "f":
            elements = st.floats(width=32, allow_nan=True, allow_infinity=True)
        else:
            elements = st.integers(0, np.iinfo(spec.dtype).max)
        values = draw(hnp.arrays(spec.dtype, (n, *spec.shape), elements=elements))
        t = draw(hnp.arrays(np.int64, n, elements=st.integers(0, 2**63 - 1)))
        if draw(st.booleans()):  # a counter, possibly crossing 2**32
            seq0 = draw(st.integers(0, 2**40))
            steps = draw(hnp.arrays(np.int64, n, elements=st.integers(0, 2**31 - 1)))
            seq = seq0 + np.cumsum(steps) - steps[0]
        else:  # anything at all
            seq = draw(hnp.arrays(np.int64, n, elements=st.integers(-(2**63), 2**63 - 1)))
        chunk = draw(st.integers(200, 5000))
        return FrameBlock(name, t, seq, values), chunk

    return frames()


@settings(max_examples=60, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(_frames_strategy())
def test_round_trip_generated_frames(tmp_path, case):
    block, chunk = case
    path = tmp_path / "h.mcap"
    with McapWriter(path, header_for([block.stream]), chunk_size=chunk) as w:
        half = len(block) // 2
        for part in (slice(0, half), slice(half, None)):
            if len(block.t_ns[part]):
                w.write_block(FrameBlock(block.stream, block.t_ns[part], block.seq[part], block.values[part]))
    rec = McapReader(path).load()
    data = rec.streams[block.stream]
    np.testing.assert_array_equal(data.t_ns, block.t_ns)
    np.testing.assert_array_equal(data.seq, block.seq)
    # NaN where NaN was, equal values elsewhere (poses go through float64 metres and back)
    got, want = data.values, block.values
    if want.dtype.kind == "f":
        assert np.array_equal(np.isnan(got), np.isnan(want))
        np.testing.assert_array_equal(np.where(np.isnan(want), 0, got), np.where(np.isnan(want), 0, want))
    else:
        np.testing.assert_array_equal(got, want)
    assert validate(path) == []


def test_sequence_wraps_and_jumps(tmp_path):
    spec = STREAMS["cyberglove/joints"]
    seq = np.array([2**32 - 3, 2**32 - 2, 2**32 - 1, 2**32, 2**32 + 1, 2**33 - 7, 2**33 + 8, 2**33 + 3 * 10**9,
                    2**40, -5, -4, 0, 1, 0])
    block = FrameBlock(spec.name, T0 + np.arange(len(seq)), seq, np.ones((len(seq), *spec.shape), spec.dtype))
    path = tmp_path / "w.mcap"
    with McapWriter(path, header_for([spec.name]), chunk_size=200) as w:
        w.write_block(block)
    assert McapReader(path).load().streams[spec.name].seq.tolist() == seq.tolist()
    assert validate(path) == []
    from mcap.reader import make_reader

    with open(path, "rb") as f:  # the wraps at 2**32 need no base record; the jumps do
        names = [m.name for m in make_reader(f).iter_metadata()]
    assert names.count("handle.seq_base") == 2  # at 2**40 and at -5 (-4 -> 0 is a plain wrap)


@pytest.mark.parametrize("name", list(STREAMS))
def test_frame_by_frame_writes_match_blocks(tmp_path, name):
    """write(frame) has its own fast path; mixed with write_block it must give the same samples."""
    block = synth(name, 120)
    block.seq[60:] += 2**40  # a jump that needs a seq base record, taken in the per-frame path
    path = tmp_path / "f.mcap"
    with McapWriter(path, header_for([name]), chunk_size=3000) as w:
        for k, frame in enumerate(block.frames()):
            if 30 <= k < 50:
                continue
            w.write(frame)
            if k == 29:
                w.write_block(FrameBlock(name, block.t_ns[30:50], block.seq[30:50], block.values[30:50]))
    assert validate(path) == []
    rec = McapReader(path).load()
    assert_same(rec.streams[name], block)
    assert rec.footer.streams[name].count == 120


def test_empty_recording(tmp_path):
    path = tmp_path / "empty.mcap"
    with McapWriter(path, header_for(["rubik/taxels", "rubik/accel"])):
        pass
    assert validate(path) == []
    rec = McapReader(path).load()
    assert {k: v.values.shape for k, v in rec.streams.items()} == {"rubik/taxels": (0, 6, 9), "rubik/accel": (0, 6, 3)}
    assert rec.footer.closed == "clean" and rec.problems == []
    assert mcap_summary(path).statistics.message_count == 0


def test_flush_makes_samples_readable_while_open(tmp_path):
    path = tmp_path / "open.mcap"
    block = synth("sensing_can/accel", 250)
    w = McapWriter(path, header_for(["sensing_can/accel"]), flush_interval_s=60.0)
    try:
        w.write_block(block)
        w.flush()
        rec = McapReader(path, strict=False).load()  # a file still being written reads like a cut one
        assert_same(rec.streams["sensing_can/accel"], block)
        assert rec.footer is None and any("truncated" in p for p in rec.problems)
    finally:
        w.close()
    assert not w._flusher.is_alive()
    assert validate(path) == []


def test_bad_input_to_writer(tmp_path):
    spec = STREAMS["cyberglove/joints"]
    values = np.ones((1, *spec.shape), spec.dtype)
    with McapWriter(tmp_path / "b.mcap", header_for([spec.name])) as w:
        with pytest.raises(FormatError, match="not declared"):
            w.write_block(FrameBlock("cyberglove/status", [T0], [0], np.zeros((1, 1), np.uint8)))
        with pytest.raises(FormatError, match="negative t_ns"):
            w.write_block(FrameBlock(spec.name, [-5], [0], values))
        w.write_block(FrameBlock(spec.name, [T0], [0], values))
    with pytest.raises(FormatError, match="closed"):
        w.write_block(FrameBlock(spec.name, [T0], [1], values))
    with pytest.raises(FormatError, match="compression"):
        McapWriter(tmp_path / "c.mcap", header_for([spec.name]), compression="brotli")
    assert McapReader(tmp_path / "b.mcap").load().streams[spec.name].seq.tolist() == [0]


def test_error_exit_records_reason(tmp_path):
    path = tmp_path / "e.mcap"
    with pytest.raises(RuntimeError):
        with McapWriter(path, header_for(["tekscan/pressure"])) as w:
            w.write_block(synth("tekscan/pressure", 10))
            raise RuntimeError("device unplugged")
    r = McapReader(path)
    assert r.footer.closed == "error" and "device unplugged" in r.footer.reason
    assert len(r.load().streams["tekscan/pressure"]) == 10


@pytest.mark.parametrize("compression", ["zstd", "lz4", ""])
def test_compressions(tmp_path, compression):
    block = synth("rubik/taxels", 800)
    path = tmp_path / "c.mcap"
    write_file(path, [block], compression=compression, chunk_size=20_000)
    assert validate(path) == []
    assert {ci.compression for ci in mcap_summary(path).chunk_indexes} == {compression}
    assert_same(McapReader(path).load().streams["rubik/taxels"], block)


def test_chunks_hold_one_stream_and_respect_size(tmp_path):
    blocks = [synth("polhemus/pose", 900), synth("polhemus/counters", 900)]
    path = tmp_path / "p.mcap"
    write_file(path, blocks, chunk_size=30_000)
    summary = mcap_summary(path)
    assert len(summary.chunk_indexes) > 4
    for ci in summary.chunk_indexes:
        assert len(ci.message_index_offsets) == 1
        assert ci.uncompressed_size <= 30_000 + LAYOUTS["polhemus/pose"].size + 31


# -- metadata and schemas ----------------------------------------------------
def test_metadata_records_and_channels(tmp_path):
    from mcap.reader import make_reader

    block = synth("sensing_can/taxels", 300)
    path = tmp_path / "m.mcap"
    header = write_file(path, [block, synth("sensing_can/accel", 300)])
    with open(path, "rb") as f:
        reader = make_reader(f)
        meta = list(reader.iter_metadata())
        summary = reader.get_summary()
    names = [m.name for m in meta]
    assert names == [META_HEADER, META_CLOCK, META_CLOCK, META_FOOTER]
    assert json.loads(meta[0].metadata["json"]) == header.to_dict()
    assert json.loads(meta[1].metadata["json"])["offset_ns"] == 1000
    footer = json.loads(meta[-1].metadata["json"])
    assert footer["streams"]["sensing_can/taxels"]["count"] == 300 and footer["closed"] == "clean"
    topics = {c.topic: (summary.schemas[c.schema_id].name, c.message_encoding, c.metadata.get("stream"))
              for c in summary.channels.values()}
    assert topics == {
        "/sensing_can/taxels": ("sensor_msgs/msg/Image", "cdr", "sensing_can/taxels"),
        "/sensing_can/accel": ("handle_msgs/msg/SensingCanAccel", "cdr", "sensing_can/accel"),
        "/events": ("foxglove.Log", "json", None),  # outages, notes and markers, for viewers
    }
    encodings = {s.name: s.encoding for s in summary.schemas.values()}
    assert encodings.pop("foxglove.Log") == "jsonschema"
    assert set(encodings.values()) == {"ros2msg"}


def test_every_stream_message_has_its_layout_size():
    for name, lay in LAYOUTS.items():
        assert lay.stream.name == name
        assert lay.dtype.itemsize == lay.size == len(lay.template)


# -- independent readers -----------------------------------------------------
@pytest.mark.parametrize("device", DEVICES)
def test_mcap_package_reads_and_decodes_everything(tmp_path, device):
    """Only the mcap and mcap_ros2 packages here: no project code reads the file."""
    from mcap.reader import make_reader
    from mcap_ros2.decoder import DecoderFactory

    blocks = {s.name: synth(s.name, 400, seed=1) for s in device_streams(device)}
    path = tmp_path / "i.mcap"
    write_file(path, list(blocks.values()), chunk_size=10_000)
    with open(path, "rb") as f:
        reader = make_reader(f, decoder_factories=[DecoderFactory()], validate_crcs=True)
        summary = reader.get_summary()
        stats = summary.statistics
        assert stats.message_count == 400 * len(blocks)
        assert stats.chunk_count == len(summary.chunk_indexes) > 0
        assert stats.metadata_count == 4
        by_topic = {c.topic: cid for cid, c in summary.channels.items()}
        for name in blocks:
            assert stats.channel_message_counts[by_topic["/" + name]] == 400
            # the channel's units are those of its messages' values (what Foxglove shows)
            meta = summary.channels[by_topic["/" + name]].metadata
            assert meta["catalog_units"] == stream(name).units
            want = "m; unit quaternion (x, y, z, w: w last)" if name == "polhemus/pose" else stream(name).units
            assert meta["units"] == want
        decoded: dict[str, list] = {}
        for schema, channel, message, msg in reader.iter_decoded_messages(log_time_order=False):
            decoded.setdefault(channel.topic[1:], []).append((message, msg))
    # the file front to back without the summary, as a streaming reader does, checking every CRC
    from mcap.reader import NonSeekingReader

    with open(path, "rb") as f:
        streamed = sum(1 for _ in NonSeekingReader(f, validate_crcs=True).iter_messages())
    assert streamed == stats.message_count
    for name, block in blocks.items():
        got = decoded[name]
        assert len(got) == 400
        assert [m.log_time for m, _ in got] == block.t_ns.tolist()
        assert [m.sequence for m, _ in got] == block.seq.tolist()
        for k in (0, 199, 399):
            _check_decoded(name, got[k][1], block, k)


def _check_decoded(name: str, msg, block: FrameBlock, k: int) -> None:
    t = int(block.t_ns[k])
    assert (msg.header.stamp.sec, msg.header.stamp.nanosec) == divmod(t, 1_000_000_000)
    v = block.values[k]
    if LAYOUTS[name].schema_name == "sensor_msgs/msg/Image":
        assert (msg.height, msg.width) == (19, 19) if name == "tekscan/pressure" else v.shape
        assert msg.encoding == ("mono8" if v.dtype.itemsize == 1 else "mono16")
        assert msg.step == msg.width * v.dtype.itemsize
        assert bytes(msg.data) == v.astype(v.dtype.newbyteorder("<")).tobytes()
    elif name == "polhemus/pose":
        assert msg.header.frame_id == "polhemus_source" and len(msg.poses) == 8
        for s, pose in enumerate(msg.poses):
            got = [pose.position.x * 100, pose.position.y * 100, pose.position.z * 100,
                   pose.orientation.w, pose.orientation.x, pose.orientation.y, pose.orientation.z]
            np.testing.assert_allclose(got, v[s].astype(np.float64), rtol=1e-12)
    elif name == "polhemus/counters":
        assert list(msg.timestamp_ms) == v[:, 0].tolist() and list(msg.frame) == v[:, 1].tolist()
    elif name.endswith("/accel"):
        assert [list(msg.x), list(msg.y), list(msg.z)] == v.T.tolist()
    elif name == "cyberglove/status":
        assert list(bytes(msg.status)) == v.tolist()
    else:
        assert list(bytes(msg.raw)) == v.tolist()


def test_reads_chunks_mixing_channels_from_another_writer(tmp_path):
    """A file from the mcap_ros2 writer (both channels in each chunk) imports through the fallback path."""
    from mcap_ros2.writer import Writer

    taxels, accel = synth("rubik/taxels", 300), synth("rubik/accel", 300)
    header = header_for(["rubik/taxels", "rubik/accel"])
    path = tmp_path / "foreign.mcap"
    with open(path, "wb") as f:
        w = Writer(f, chunk_size=9000)
        schemas = {n: w.register_msgdef(LAYOUTS[n].schema_name, LAYOUTS[n].schema_text) for n in ("rubik/taxels", "rubik/accel")}
        w._writer.add_metadata(META_HEADER, {"json": json.dumps(header.to_dict())})
        for k in range(300):
            t = int(taxels.t_ns[k])
            hdr = {"stamp": {"sec": t // 10**9, "nanosec": t % 10**9}}
            img = {"header": {**hdr, "frame_id": "rubik_taxels"}, "height": 6, "width": 9, "encoding": "mono16",
                   "is_bigendian": 0, "step": 18, "data": taxels.values[k].astype("<u2").tobytes()}
            a = accel.values[k]
            acc = {"header": {**hdr, "frame_id": "rubik_accel"}, "x": a[:, 0].tolist(), "y": a[:, 1].tolist(), "z": a[:, 2].tolist()}
            w.write_message("/rubik/taxels", schemas["rubik/taxels"], img, log_time=t, publish_time=t, sequence=k)
            w.write_message("/rubik/accel", schemas["rubik/accel"], acc, log_time=t, publish_time=t, sequence=k)
        w.finish()
    rec = McapReader(path).load()
    assert rec.problems == []
    assert_same(rec.streams["rubik/taxels"], taxels)
    assert_same(rec.streams["rubik/accel"], accel)


# -- truncation --------------------------------------------------------------
@pytest.fixture(scope="module")
def multi_chunk_file(tmp_path_factory):
    path = tmp_path_factory.mktemp("mcap") / "full.mcap"
    blocks = [synth("polhemus/pose", 600), synth("polhemus/counters", 600)]
    write_file(path, blocks, piece=40, chunk_size=12_000)
    return path, blocks


def _chunk_layout(path):
    """(offset, end, channel topic, message count) of every chunk, from the mcap package's summary."""
    summary = mcap_summary(path)
    out = []
    for ci in summary.chunk_indexes:
        (cid,) = ci.message_index_offsets
        count = (ci.message_index_length - 9 - 2 - 4) // 16
        out.append((ci.chunk_start_offset, ci.chunk_start_offset + ci.chunk_length, summary.channels[cid].topic[1:], count))
    return out


def test_truncated_at_many_cut_points(tmp_path, multi_chunk_file):
    full, blocks = multi_chunk_file
    data = full.read_bytes()
    chunks = _chunk_layout(full)
    (meta,) = [m for m in mcap_summary(full).metadata_indexes if m.name == META_HEADER]
    header_end = meta.offset + meta.length
    rng = np.random.default_rng(5)
    cuts = sorted(set(
        [1, 8, 20, header_end - 1, header_end + 3]
        + [c[1] for c in chunks[:-1]] + [c[1] + 5 for c in chunks[:-1]] + [c[0] + 30 for c in chunks]
        + rng.integers(header_end, len(data) - 1, 25).tolist()
        + [len(data) - 1, len(data) - 8, len(data) - 40]
    ))
    for cut in cuts:
        path = tmp_path / f"cut{cut}.mcap"
        path.write_bytes(data[:cut])
        with pytest.raises(TruncatedRecordingError) as err:
            McapReader(path)
        assert str(path) in str(err.value) and err.value.position is not None and err.value.position <= cut
        if cut < header_end:  # nothing to import; with the channels intact the header is rebuilt from them
            try:
                rec = McapReader(path, strict=False).load()
            except TruncatedRecordingError:
                continue
            assert all(len(s) == 0 for s in rec.streams.values())
            assert any("header rebuilt" in p for p in rec.problems)
            continue
        r = McapReader(path, strict=False)
        rec = r.load()
        assert any("truncated" in p for p in rec.problems), (cut, rec.problems)
        for b in blocks:
            expected = sum(n for start, end, topic, n in chunks if topic == b.stream and end <= cut)
            got = rec.streams[b.stream]
            assert len(got) == expected, (cut, b.stream)
            np.testing.assert_array_equal(got.seq, b.seq[:expected])
            np.testing.assert_array_equal(got.values, b.values[:expected])
        assert validate(path) != []


def test_empty_and_foreign_files(tmp_path):
    empty = tmp_path / "empty.mcap"
    empty.write_bytes(b"")
    with pytest.raises(TruncatedRecordingError, match="empty"):
        McapReader(empty)
    junk = tmp_path / "junk.mcap"
    junk.write_bytes(b"this is not an mcap file at all" * 10)
    with pytest.raises(CorruptRecordingError, match="magic"):
        McapReader(junk)
    assert validate(empty) and validate(junk)


# -- corruption --------------------------------------------------------------
def _middle_chunk(path):
    chunks = _chunk_layout(path)
    return chunks[len(chunks) // 2], chunks


def _expected_without(chunks, blocks, dropped):
    out = {}
    for b in blocks:
        keep = []
        pos = 0
        for c in chunks:
            if c[2] != b.stream:
                continue
            if c not in dropped:
                keep.extend(range(pos, pos + c[3]))
            pos += c[3]
        out[b.stream] = np.array(keep, dtype=np.intp)
    return out


@pytest.mark.parametrize("compression", ["zstd", ""])
def test_corrupted_chunk_content(tmp_path, multi_chunk_file, compression):
    full, blocks = multi_chunk_file
    if compression == "":
        full = tmp_path / "plain.mcap"
        write_file(full, blocks, piece=40, chunk_size=12_000, compression="")
    (start, end, topic, n), chunks = _middle_chunk(full)
    data = bytearray(full.read_bytes())
    mid = (start + end) // 2
    data[mid : mid + 16] = bytes(16)[: len(data[mid : mid + 16])] if data[mid : mid + 16] != bytes(16) else b"\xff" * 16
    path = tmp_path / "bad.mcap"
    path.write_bytes(data)
    with pytest.raises(CorruptRecordingError) as err:
        McapReader(path).load()
    assert err.value.position == start and str(path) in str(err.value)
    if compression == "":
        assert "CRC" in str(err.value)
    rec = McapReader(path, strict=False).load()
    assert len(rec.problems) == 1 and f"byte {start}" in rec.problems[0] and f"{n} messages" in rec.problems[0]
    expected = _expected_without(chunks, blocks, [(start, end, topic, n)])
    for b in blocks:
        np.testing.assert_array_equal(rec.streams[b.stream].seq, b.seq[expected[b.stream]])
        np.testing.assert_array_equal(rec.streams[b.stream].values, b.values[expected[b.stream]])
    problems = validate(path)
    assert any(f"chunk at byte {start}" in p for p in problems)


def test_garbage_over_a_record_in_the_middle(tmp_path, multi_chunk_file):
    full, blocks = multi_chunk_file
    (start, end, topic, n), chunks = _middle_chunk(full)
    data = bytearray(full.read_bytes())
    data[start : start + 40] = np.random.default_rng(1).integers(0x10, 0xFF, 40, dtype=np.uint8).tobytes()
    path = tmp_path / "garbage.mcap"
    path.write_bytes(data)
    with pytest.raises(CorruptRecordingError) as err:
        McapReader(path)
    assert err.value.position == start and "bad record" in str(err.value)
    rec = McapReader(path, strict=False).load()
    assert rec.footer is not None and rec.footer.closed == "clean"
    assert any(f"damaged bytes {start}.." in p for p in rec.problems), rec.problems
    expected = _expected_without(chunks, blocks, [(start, end, topic, n)])
    for b in blocks:
        np.testing.assert_array_equal(rec.streams[b.stream].seq, b.seq[expected[b.stream]])
    assert validate(path)


def test_garbage_inserted_between_records(tmp_path, multi_chunk_file):
    full, blocks = multi_chunk_file
    (start, end, topic, n), chunks = _middle_chunk(full)
    data = full.read_bytes()
    junk = b"\x06garbage line from a confused serial port\r\n" * 3
    path = tmp_path / "inserted.mcap"
    path.write_bytes(data[:start] + junk + data[start:])
    with pytest.raises(CorruptRecordingError) as err:
        McapReader(path)
    assert err.value.position == start
    rec = McapReader(path, strict=False).load()
    for b in blocks:  # nothing lost: the scan resynchronises at the next chunk
        np.testing.assert_array_equal(rec.streams[b.stream].seq, b.seq)
    assert any(f"damaged bytes {start}..{start + len(junk)}" in p for p in rec.problems), rec.problems


@settings(max_examples=100, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(data=st.data())
def test_random_damage_keeps_every_intact_chunk(tmp_path, multi_chunk_file, data):
    """Garbage written over or into any place: no crash, no wrong sample, every untouched chunk read."""
    full, blocks = multi_chunk_file
    raw = full.read_bytes()
    chunks = _chunk_layout(full)
    at = data.draw(st.integers(8, len(raw) - 1), label="offset")
    junk = data.draw(st.binary(min_size=1, max_size=64), label="garbage")
    insert = data.draw(st.booleans(), label="insert")
    damaged = raw[:at] + junk + raw[at if insert else at + len(junk):]
    path = tmp_path / "damaged.mcap"
    path.write_bytes(damaged)
    in_head = at < chunks[0][0]  # schemas, channels, header metadata
    try:
        rec = McapReader(path, strict=False).load()
    except CorruptRecordingError:
        assert in_head
        return
    if damaged != raw:  # the reader may not need the damaged bytes (an index), the validator notices
        assert validate(path)
    hit_end = at + (0 if insert else len(junk))
    for b in blocks:
        got = rec.streams.get(b.stream)
        if got is None:
            assert in_head
            continue
        # every sample returned is a true one
        assert np.all((got.seq >= 0) & (got.seq < len(b)))
        np.testing.assert_array_equal(got.values, b.values[got.seq])
        np.testing.assert_array_equal(got.t_ns, b.t_ns[got.seq])
        if in_head:
            continue
        pos = 0
        for start, end, topic, n in chunks:
            if topic != b.stream:
                continue
            untouched = end <= at or start >= hit_end if not insert else end <= at or start >= at
            if untouched:
                assert np.isin(np.arange(pos, pos + n), got.seq).all(), (start, end, at, insert)
            pos += n


def test_validate_reports_crc_and_statistics(tmp_path, multi_chunk_file):
    full, _ = multi_chunk_file
    assert validate(full) == []
    summary = mcap_summary(full)
    data = bytearray(full.read_bytes())
    body_len = 46 + 10 * len(summary.statistics.channel_message_counts)
    pattern = b"\x0b" + body_len.to_bytes(8, "little") + summary.statistics.message_count.to_bytes(8, "little")
    pos = bytes(data).index(pattern)
    data[pos + 9 : pos + 17] = (summary.statistics.message_count + 1).to_bytes(8, "little")
    path = tmp_path / "stats.mcap"
    path.write_bytes(data)
    problems = validate(path)
    assert any("summary CRC mismatch" in p for p in problems)
    assert any("message_count" in p for p in problems)


def test_validate_reports_missing_metadata(tmp_path):
    from mcap.writer import Writer

    path = tmp_path / "nometa.mcap"
    with open(path, "wb") as f:
        w = Writer(f)
        w.start(profile="ros2")
        w.finish()
    problems = validate(path)
    assert any(META_HEADER in p for p in problems) and any(META_FOOTER in p for p in problems)


# -- crash safety ------------------------------------------------------------
WRITER_CHILD = textwrap.dedent(
    """
    import sys, time
    import numpy as np
    from formats.frames import FrameBlock
    from formats.mcap.io import McapWriter
    from formats.meta import Header
    from acq_synthetic.signals import SignalSource

    path, run_s = sys.argv[1], float(sys.argv[2])
    name, rate, per = "tekscan/pressure", 500.0, 5
    src = SignalSource("tekscan")
    w = McapWriter(path, Header(device="tekscan", streams=[name]), flush_interval_s=1.0)
    start = time.monotonic()
    k = 0
    while time.monotonic() - start < run_s:
        due = start + (k + per) / rate
        delay = due - time.monotonic()
        if delay > 0:
            time.sleep(delay)  # the device's pace
        t = (k + np.arange(per)) / rate
        w.write_block(FrameBlock(name, time.time_ns() + np.zeros(per, np.int64), k + np.arange(per), src.block(name, t)))
        k += per
        print("W", k - 1, time.monotonic_ns(), flush=True)
    print("IDLE", k - 1, flush=True)
    sys.stdin.read()  # keep the writer open until killed
    """
)


def _start_writer(path, run_s: float):
    env = {**os.environ, "PYTHONPATH": str(REPO)}
    return subprocess.Popen(
        [sys.executable, "-c", WRITER_CHILD, str(path), str(run_s)],
        stdin=subprocess.PIPE, stdout=subprocess.PIPE, text=True, env=env, cwd=REPO,
    )


def _kill(proc) -> None:
    if proc.poll() is None:
        os.kill(proc.pid, signal.SIGKILL)
    proc.wait(timeout=10)
    for pipe in (proc.stdin, proc.stdout):
        pipe.close()


def test_writer_left_open_at_exit_still_writes_its_samples(tmp_path):
    path = tmp_path / "left-open.mcap"
    code = textwrap.dedent(
        """
        import sys
        from tests.test_mcap_format import synth, header_for
        from formats.mcap.io import McapWriter
        w = McapWriter(sys.argv[1], header_for(["rubik/accel"]), flush_interval_s=60)
        w.write_block(synth("rubik/accel", 77))
        """
    )
    env = {**os.environ, "PYTHONPATH": str(REPO)}
    subprocess.run([sys.executable, "-c", code, str(path)], check=True, env=env, cwd=REPO, timeout=60)
    rec = McapReader(path, strict=False).load()
    assert_same(rec.streams["rubik/accel"], synth("rubik/accel", 77))


def test_sigkill_while_writing_keeps_samples_older_than_a_second(tmp_path):
    path = tmp_path / "killed.mcap"
    proc = _start_writer(path, 60.0)
    written: list[tuple[int, int]] = []  # (last seq, monotonic ns after write_block returned)
    try:
        for line in proc.stdout:
            kind, seq, t = line.split()
            written.append((int(seq), int(t)))
            if written[-1][1] - written[0][1] > 3.2e9:
                break
        kill_ns = time.monotonic_ns()
        os.kill(proc.pid, signal.SIGKILL)
    finally:
        _kill(proc)
    old_enough = [seq for seq, t in written if t < kill_ns - 1_000_000_000]
    assert old_enough, "the writer never got going"
    with pytest.raises(TruncatedRecordingError):
        McapReader(path)
    rec = McapReader(path, strict=False).load()
    data = rec.streams["tekscan/pressure"]
    assert len(data) >= old_enough[-1] + 1
    np.testing.assert_array_equal(data.seq, np.arange(len(data)))
    assert rec.footer is None and any("truncated" in p for p in rec.problems)


def test_sigkill_of_an_idle_writer_loses_nothing(tmp_path):
    """With no new samples the background flush still closes the open chunk."""
    path = tmp_path / "idle.mcap"
    proc = _start_writer(path, 1.5)
    try:
        last = None
        for line in proc.stdout:
            kind, seq, _ = (line.split() + [""])[:3]
            if kind == "IDLE":
                last = int(seq)
                break
        assert last is not None
        deadline = time.monotonic() + 10.0
        count = 0
        while time.monotonic() < deadline:  # wait for the chunk to reach the file (no further writes come)
            count = len(McapReader(path, strict=False).load().streams["tekscan/pressure"])
            if count == last + 1:
                break
            time.sleep(0.05)
    finally:
        _kill(proc)
    assert count == last + 1
    rec = McapReader(path, strict=False).load()
    np.testing.assert_array_equal(rec.streams["tekscan/pressure"].seq, np.arange(last + 1))
