"""The shared frame codec: CRC, encoding, and a decoder that survives garbage, truncation and corruption."""

from __future__ import annotations

import pytest
from hypothesis import assume, given, settings
from hypothesis import strategies as st

from acq_wire.command_serving import CommandReader
from acq_wire.framing import (
    KIND_DATA,
    KIND_ERROR,
    KIND_REPLY,
    FrameDecoder,
    Packet,
    SeqUnwrapper,
    crc16,
    format_fields,
    parse_fields,
)
from acq_wire.sensing_can import SENSING_CAN_FORMAT
from acq_wire.tekscan import TEKSCAN_FORMAT

FORMATS = {"tekscan": TEKSCAN_FORMAT, "sensing_can": SENSING_CAN_FORMAT}


def crc16_bitwise(data: bytes) -> int:
    """CRC-16/CCITT-FALSE straight from its definition, to check the fast one."""
    crc = 0xFFFF
    for byte in data:
        crc ^= byte << 8
        for _ in range(8):
            crc = ((crc << 1) ^ 0x1021) if crc & 0x8000 else (crc << 1)
            crc &= 0xFFFF
    return crc


def test_crc_check_value():
    assert crc16(b"123456789") == 0x29B1
    assert crc16_bitwise(b"123456789") == 0x29B1


@given(st.binary(max_size=600))
def test_crc_matches_its_definition(data):
    assert crc16(data) == crc16_bitwise(data)


def test_worked_examples_from_the_docs():
    # docs/framings.md works these two frames out byte by byte
    assert SENSING_CAN_FORMAT.encode_reply("STOP").hex(" ") == "a5 43 52 04 00 00 00 53 54 4f 50 f6 b1"
    tek = TEKSCAN_FORMAT.encode_data(258, bytes([0, 1, 2, 255]))
    assert tek.hex(" ") == "a5 54 44 04 00 02 01 04 00 00 01 02 ff 12 6c"


def _sample_frame(fmt, seq: int, fill: int) -> bytes:
    if fmt is TEKSCAN_FORMAT:
        return fmt.encode_data(seq, bytes([fill % 256]) * 361)
    return fmt.encode_data(seq, bytes([fill % 256]) * 80)


def _packets(fmt, frames: list[bytes]) -> list[Packet]:
    return FrameDecoder(fmt).feed(b"".join(frames))


@pytest.mark.parametrize("name", FORMATS)
def test_round_trip_of_data_reply_and_error(name):
    fmt = FORMATS[name]
    frames = [
        _sample_frame(fmt, 65535, 7),
        fmt.encode_reply("ID", "serial=X"),
        fmt.encode_error("FOO", "unknown command"),
    ]
    got = _packets(fmt, frames)
    assert [p.kind for p in got] == [KIND_DATA, KIND_REPLY, KIND_ERROR]
    assert got[0].seq == 65535 and got[0].payload == bytes([7]) * len(got[0].payload)
    assert got[0].count == (361 if name == "tekscan" else 0)
    assert got[1].text == "ID serial=X" and got[2].text == "FOO unknown command"


@pytest.mark.parametrize("name", FORMATS)
@given(n=st.integers(1, 12), cuts=st.lists(st.integers(0, 5000), max_size=20))
@settings(max_examples=60)
def test_any_split_of_the_byte_stream_decodes_the_same(name, n, cuts):
    fmt = FORMATS[name]
    stream = b"".join(_sample_frame(fmt, s, s) for s in range(n))
    dec = FrameDecoder(fmt)
    got: list[Packet] = []
    last = 0
    for cut in sorted(c % (len(stream) + 1) for c in cuts) + [len(stream)]:
        got += dec.feed(stream[last:cut])
        last = cut
    assert [p.seq for p in got] == list(range(n))
    assert dec.errors == 0 and dec.skipped_bytes == 0


@pytest.mark.parametrize("name", FORMATS)
@given(garbage=st.lists(st.binary(max_size=400), min_size=1, max_size=6), sync_rich=st.booleans())
@settings(max_examples=80)
def test_every_valid_frame_around_garbage_is_decoded(name, garbage, sync_rich):
    fmt = FORMATS[name]
    if sync_rich:  # sprinkle sync words and plausible headers into the garbage
        garbage = [g[: len(g) // 2] + fmt.sync + b"D" + g[len(g) // 2 :] for g in garbage]
    valid = [_sample_frame(fmt, s, s) for s in range(len(garbage) + 1)]
    stream = valid[0] + b"".join(g + f for g, f in zip(garbage, valid[1:]))
    dec = FrameDecoder(fmt)
    got = dec.feed(stream)
    assume(len(got) == len(valid))  # garbage that by chance is itself a valid frame is not garbage
    assert [p.seq for p in got] == list(range(len(valid)))
    assert dec.errors == sum(1 for g in garbage if g)
    assert dec.skipped_bytes == sum(map(len, garbage))


@pytest.mark.parametrize("name", FORMATS)
@given(victim=st.integers(0, 4), cut=st.integers(1, 400))
@settings(max_examples=60)
def test_truncated_frame_costs_only_itself(name, victim, cut):
    fmt = FORMATS[name]
    frames = [_sample_frame(fmt, s, s) for s in range(6)]
    frames[victim] = frames[victim][: min(cut, len(frames[victim]) - 1)]
    dec = FrameDecoder(fmt)
    got = dec.feed(b"".join(frames))
    assert [p.seq for p in got] == [s for s in range(6) if s != victim]
    assert dec.errors == 1


@pytest.mark.parametrize("name", FORMATS)
@given(victim=st.integers(0, 4), offset=st.integers(0, 400), flip=st.integers(1, 255))
@settings(max_examples=80)
def test_corrupted_byte_loses_only_its_frame(name, victim, offset, flip):
    fmt = FORMATS[name]
    frames = [_sample_frame(fmt, s, s) for s in range(6)]
    bad = bytearray(frames[victim])
    bad[offset % len(bad)] ^= flip
    frames[victim] = bytes(bad)
    dec = FrameDecoder(fmt)
    got = dec.feed(b"".join(frames))
    assert [p.seq for p in got] == [s for s in range(6) if s != victim]
    assert dec.errors == 1
    assert "tekscan" in dec.last_error or "sensing_can" in dec.last_error


@pytest.mark.parametrize("name", FORMATS)
@given(chunks=st.lists(st.binary(max_size=700), max_size=30))
@settings(max_examples=100)
def test_random_bytes_never_raise_and_the_buffer_stays_bounded(name, chunks):
    fmt = FORMATS[name]
    dec = FrameDecoder(fmt)
    for chunk in chunks:
        dec.feed(chunk)
        assert len(dec._buf) <= fmt.header_size + fmt.max_payload + 2
    got = dec.feed(_sample_frame(fmt, 9, 9) * 3)  # the decoder recovers after any history
    assert [p.seq for p in got][-2:] == [9, 9]


def test_oversized_length_is_rejected_without_waiting():
    fmt = SENSING_CAN_FORMAT
    header = fmt.sync + bytes([KIND_REPLY]) + (5000).to_bytes(2, "little") + b"\0\0"
    dec = FrameDecoder(fmt)
    got = dec.feed(header + _sample_frame(fmt, 1, 1))
    assert [p.seq for p in got] == [1]
    assert "bad header" in dec.last_error


def test_data_frame_with_wrong_length_for_the_device_is_rejected():
    wrong = SENSING_CAN_FORMAT.encode_data(3, b"x" * 79)  # CRC is fine, the size is not
    dec = FrameDecoder(SENSING_CAN_FORMAT)
    assert dec.feed(wrong + _sample_frame(SENSING_CAN_FORMAT, 4, 4))[0].seq == 4
    assert dec.errors == 1


def test_command_reader_splits_lines_and_flags_overlong_ones():
    r = CommandReader(max_line=16)
    assert r.feed(b"ID\r\nSTA") == ["ID"]
    assert r.feed(b"RT\n\nrate 5\r") == ["START", "rate 5"]
    assert r.feed(b"X" * 40) == []
    assert r.feed(b"YY\nSTOP\n") == [None, "STOP"]


@given(st.dictionaries(st.from_regex(r"[a-z_]{1,8}", fullmatch=True), st.text(max_size=20), max_size=6))
def test_fields_round_trip(fields):
    assert parse_fields(format_fields(fields)) == fields


def test_seq_unwrapper_counts_through_wraps_and_restarts():
    u = SeqUnwrapper(bits=16)
    assert [u(s) for s in (0, 1, 2, 65534)] == [0, 1, 2, 65534]
    assert [u(s) for s in (65535, 0, 1, 5)] == [65535, 65536, 65537, 65541]
    u.restart()
    assert u(0) == 65542


def test_command_reader_flags_a_long_line_that_arrives_in_one_piece():
    assert CommandReader(max_line=16).feed(b"Y" * 40 + b"\nID\n") == [None, "ID"]


@pytest.mark.parametrize("name", FORMATS)
def test_abandon_frees_a_reply_stuck_behind_a_truncated_frame(name):
    fmt = FORMATS[name]
    dec = FrameDecoder(fmt)
    stuck = _sample_frame(fmt, 1, 1)[:20] + fmt.encode_reply("STOP")  # then the link goes quiet
    assert dec.feed(stuck) == [] and dec.pending == len(stuck)
    got = dec.abandon()
    assert [p.text for p in got] == ["STOP"] and dec.pending == 0
    assert dec.errors == 1 and "frame never completed" in dec.last_error
    assert dec.abandon() == []
