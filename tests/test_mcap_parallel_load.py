"""MCAP load: whole chunks decoded and copied into their rows by the worker threads give exactly
what the chunk-by-chunk read gives, and anything unusual falls back to that read."""

from __future__ import annotations

import numpy as np
import pytest

from acq_common.errors import CorruptRecordingError
from formats.base import RecordingReader
from formats.frames import FrameBlock
from formats.mcap.reader import McapReader
from tests.test_mcap_format import synth, write_file


def chunk_by_chunk(path, strict: bool):
    """The reference: the blocks() path, concatenated."""
    return RecordingReader.load(McapReader(path, strict=strict))


def assert_same_recordings(a, b) -> None:
    assert list(a.streams) == list(b.streams)
    for name in a.streams:
        x, y = a.streams[name], b.streams[name]
        for field in ("t_ns", "seq", "t_read_ns", "values"):
            np.testing.assert_array_equal(getattr(x, field), getattr(y, field), err_msg=f"{name}.{field}")
        assert x.values.dtype == y.values.dtype
    assert (a.problems, a.clock, a.events, a.footer, a.header) == (b.problems, b.clock, b.events, b.footer, b.header)


@pytest.fixture
def spy(monkeypatch):
    """How many chunks the worker threads filled in place."""
    calls = []
    original = McapReader._fill_chunk
    monkeypatch.setattr(McapReader, "_fill_chunk", lambda self, *a: calls.append(1) or original(self, *a))
    return calls


def test_multi_stream_file_with_wrapping_counters(tmp_path, spy):
    wrap = synth("rubik/taxels", 900)
    wrap = FrameBlock(wrap.stream, wrap.t_ns, wrap.seq + 2**32 - 400, wrap.values)  # crosses 2**32 mid-file
    path = tmp_path / "cube.mcap"
    write_file(path, [wrap, synth("rubik/accel", 700)], piece=37, chunk_size=9_000)
    got = McapReader(path).load()
    assert len(spy) > 4  # the parallel fill did the work
    assert_same_recordings(got, chunk_by_chunk(path, True))
    np.testing.assert_array_equal(got.streams["rubik/taxels"].seq, wrap.seq)


def test_a_damaged_chunk_falls_back_and_is_reported_the_same(tmp_path, spy):
    path = tmp_path / "pose.mcap"
    write_file(path, [synth("polhemus/pose", 600), synth("polhemus/counters", 600)], piece=40, chunk_size=12_000,
               compression="")
    reader = McapReader(path)
    chunk = reader.scan.chunks[len(reader.scan.chunks) // 2]
    reader.close()
    data = bytearray(path.read_bytes())
    start, end = chunk.head.records
    data[(start + end) // 2] ^= 0x55  # inside the records: only the chunk's CRC shows it
    path.write_bytes(bytes(data))
    got = McapReader(path, strict=False).load()
    assert spy and got.problems and "CRC mismatch" in got.problems[0]
    assert_same_recordings(got, chunk_by_chunk(path, False))
    with pytest.raises(CorruptRecordingError) as err:
        McapReader(path).load()
    with pytest.raises(CorruptRecordingError) as ref:
        chunk_by_chunk(path, True)
    assert str(err.value) == str(ref.value)


def test_a_message_index_that_does_not_match_its_chunk_falls_back(tmp_path, spy):
    path = tmp_path / "glove.mcap"
    write_file(path, [synth("cyberglove/joints", 500)], piece=50, chunk_size=6_000)
    original = McapReader._places

    def shifted(self, stats):  # as if an index held one entry too few and the next one too many
        places = original(self, stats)
        (cid, (i, n)), = places[1].items()
        places[1][cid] = (i, n - 1)
        (cid2, (i2, n2)), = places[2].items()
        places[2][cid2] = (i2 - 1, n2 + 1)
        return places

    McapReader._places = shifted
    try:
        got = McapReader(path).load()
    finally:
        McapReader._places = original
    assert spy
    assert_same_recordings(got, chunk_by_chunk(path, True))
