"""Event records and checksums in both recording formats.

Events (outages, notes, markers) round-trip through XML and MCAP and are counted in
the footer; a changed byte that still parses is found by a strict read and by
``validate``: in XML by the per-block ``<sum>`` lines (format 1.1), in MCAP by the
chunk, data-section and summary CRCs. Files of XML format 1.0 (no checksums) still read.
"""

from __future__ import annotations

import json
import re

import mcap.reader
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

import formats
from acq_common.errors import CorruptRecordingError
from formats.frames import FrameBlock
from formats.meta import DEVICE_LOST, MARKER, NOTE, Event, Header
from formats.xml.reader import XmlReader
from importers import load

STREAM = "cyberglove/joints"
T0 = 1_767_225_600_000_000_000
PERIOD = 10_000_000


def block(first: int, n: int) -> FrameBlock:
    seq = np.arange(first, first + n, dtype=np.int64)
    values = ((seq[:, None] * 7 + np.arange(22)) % 200 + 10).astype(np.uint8)
    return FrameBlock(STREAM, T0 + seq * PERIOD, seq, values)


def events() -> list[Event]:
    return [
        Event(T0 + 5 * PERIOD, DEVICE_LOST, end_ns=T0 + 12 * PERIOD, text="port /dev/rfcomm0 went away",
              detail={"reconnects": 1}),
        Event(T0 + 20 * PERIOD, NOTE, text="subject 3, left hand <ok> & \"quoted\""),
        Event(T0 + 30 * PERIOD, MARKER, stream=STREAM, text="grasp"),
    ]


def write(path, *, blocks=4, per_block=25, with_events=True) -> None:
    """A recording whose samples are handed to the OS in ``blocks`` separate batches."""
    with formats.open_writer(path, Header(device="cyberglove", streams=[STREAM])) as w:
        for i in range(blocks):
            w.write_block(block(i * per_block, per_block))
            if with_events and i == 1:
                for e in events():
                    w.add_event(e)
            w.flush()


@pytest.mark.parametrize("suffix", [".xml", ".mcap"])
def test_events_round_trip_and_are_counted_in_the_footer(tmp_path, suffix):
    path = tmp_path / f"glove{suffix}"
    write(path)
    rec = load(path)
    assert rec.events == events()
    assert rec.footer.events == 3
    assert rec.footer.outage_ns == 7 * PERIOD
    assert [e.kind for e in rec.outages] == [DEVICE_LOST]
    assert formats.validate(path) == []


def test_mcap_events_are_foxglove_log_messages_an_independent_reader_decodes(tmp_path):
    path = tmp_path / "glove.mcap"
    write(path)
    with open(path, "rb") as f:
        logs = [(ch.topic, json.loads(msg.data)) for _, ch, msg in mcap.reader.make_reader(f).iter_messages(topics=["/events"])]
    assert [log["kind"] for _, log in logs] == [DEVICE_LOST, NOTE, MARKER]
    lost = logs[0][1]
    assert lost["level"] == 3 and lost["message"].startswith("device_lost: port")
    assert lost["timestamp"] == {"sec": (T0 + 5 * PERIOD) // 10**9, "nsec": (T0 + 5 * PERIOD) % 10**9}
    assert lost["end_ns"] == T0 + 12 * PERIOD


@settings(max_examples=60, deadline=None)
@given(text=st.text(st.characters(blacklist_categories=("Cs", "Cc", "Cn", "Co")), max_size=80),
       kind=st.from_regex(r"[a-z][a-z0-9_]{0,15}", fullmatch=True),
       start=st.integers(0, 2**62), length=st.none() | st.integers(0, 10**12),
       detail=st.dictionaries(st.text(max_size=8), st.integers() | st.text(max_size=8), max_size=3))
def test_any_event_round_trips_through_both_formats(tmp_path_factory, text, kind, start, length, detail):
    event = Event(start, kind, end_ns=None if length is None else start + length, text=text, detail=detail)
    folder = tmp_path_factory.mktemp("ev")
    for suffix in (".xml", ".mcap"):
        path = folder / f"e{suffix}"
        with formats.open_writer(path, Header(device="cyberglove", streams=[STREAM])) as w:
            w.add_event(event)
        assert load(path).events == [event], suffix


def flip_digit(path, line_no: int) -> None:
    """Change one digit of a sample value on a line: the line still parses."""
    lines = open(path, "rb").read().split(b"\n")
    m = re.search(rb"> *(\d)", lines[line_no - 1])
    digit = m.group(1)
    new = b"%d" % ((int(digit) + 9) % 10)  # one less: the value stays in range
    start = m.start(1)
    lines[line_no - 1] = lines[line_no - 1][:start] + new + lines[line_no - 1][start + 1 :]
    open(path, "wb").write(b"\n".join(lines))


def sample_lines(path) -> list[int]:
    return [i for i, line in enumerate(open(path, "rb").read().split(b"\n"), 1) if line.startswith(b"<s ")]


def test_a_changed_digit_in_xml_fails_the_strict_read_and_validate_lists_every_damaged_block(tmp_path):
    path = tmp_path / "glove.xml"
    write(path, with_events=False)
    lines = sample_lines(path)
    flip_digit(path, lines[3])  # in the first batch
    flip_digit(path, lines[80])  # in the fourth
    with pytest.raises(CorruptRecordingError, match=r"fail their checksum: their bytes changed"):
        load(path)
    problems = formats.validate(path)
    damaged = [p for p in problems if "fail their checksum" in p]
    assert len(damaged) == 2, problems
    assert damaged[0].startswith(f"{path}:")  # file:line, as xmllint and editors use
    reader = XmlReader(path, strict=False)
    got = sum(len(b) for b in reader.blocks())
    assert got == 100  # nothing dropped: kept, and said to be doubtful
    (a, b), (c, d) = reader.damaged_blocks
    assert a <= lines[3] < b and c <= lines[80] < d and b < c
    assert reader.sealed_lines > 0


def test_a_removed_xml_line_is_found_by_its_block_count(tmp_path):
    path = tmp_path / "glove.xml"
    write(path, with_events=False)
    drop = sample_lines(path)[30]
    lines = open(path, "rb").read().split(b"\n")
    del lines[drop - 1]
    open(path, "wb").write(b"\n".join(lines))
    with pytest.raises(CorruptRecordingError, match=r"24 lines where 25 were written"):
        load(path)


def test_xml_format_1_0_without_checksums_still_reads(tmp_path):
    path = tmp_path / "glove.xml"
    write(path)
    text = open(path, "rb").read()
    old = re.sub(rb'<sum n="\d+" crc="[0-9a-f]{8}"/>\n', b"", text).replace(b'version="1.2"', b'version="1.0"')
    assert b"<sum" not in old
    open(path, "wb").write(old)
    rec = load(path)
    assert len(rec.streams[STREAM]) == 100 and rec.problems == []
    assert XmlReader(path).header.format_version == "1.0"


def flip_in(path, needle: bytes, offset: int = 0) -> None:
    data = bytearray(open(path, "rb").read())
    at = data.index(needle) + offset
    data[at] = ord("1") if data[at] != ord("1") else ord("2")
    open(path, "wb").write(bytes(data))


def test_a_changed_byte_in_mcap_metadata_fails_the_strict_read_and_validate(tmp_path):
    path = tmp_path / "glove.mcap"
    write(path)
    flip_in(path, b'"created_ns":', len(b'"created_ns":') + 3)  # the header record: still valid JSON
    with pytest.raises(CorruptRecordingError, match="data section CRC mismatch"):
        load(path)
    assert any("data section CRC mismatch" in p for p in formats.validate(path))
    rec = load(path, strict=False)
    assert len(rec.streams[STREAM]) == 100
    assert any("data section CRC mismatch" in p for p in rec.problems)


def test_a_changed_byte_in_an_mcap_chunk_fails_the_strict_read(tmp_path):
    path = tmp_path / "glove.mcap"
    with formats.open_writer(path, Header(device="cyberglove", streams=[STREAM]), compression="") as w:
        w.write_block(block(0, 50))
    data = bytearray(open(path, "rb").read())
    payload = block(0, 50).values[17].tobytes()  # one message's values, uncompressed in the chunk
    at = data.index(payload) + 5
    data[at] ^= 0x01
    open(path, "wb").write(bytes(data))
    with pytest.raises(CorruptRecordingError, match="CRC mismatch of the uncompressed records"):
        load(path)
    assert any("CRC mismatch" in p for p in formats.validate(path))


@pytest.mark.parametrize("source, target", [(".xml", ".mcap"), (".mcap", ".xml")])
def test_conversion_carries_the_events_over(tmp_path, source, target):
    from importers.convert import convert

    src, dst = tmp_path / f"a{source}", tmp_path / f"b{target}"
    write(src)
    convert(str(src), str(dst), target[1:])
    rec = load(dst)
    assert rec.events == events() and rec.footer.events == 3 and rec.footer.outage_ns == 7 * PERIOD


@pytest.mark.parametrize("suffix", [".xml", ".mcap"])
def test_a_writer_without_its_flushing_thread_flushes_when_its_owner_asks(tmp_path, suffix):
    """``background_flush=False`` (a recording client's files: its writer thread drives them):
    no thread of the file's own, and :meth:`flush_if_due` hands to the OS what has waited
    about the flush interval, not what came just now."""
    import os
    import threading
    import time

    from replay.processes import wait_until

    before = set(threading.enumerate())
    path = tmp_path / f"r{suffix}"
    w = formats.open_writer(path, Header("cyberglove", [STREAM]), flush_interval_s=0.2, background_flush=False)
    assert set(threading.enumerate()) == before, "the writer started a thread"
    size = os.path.getsize(path)
    w.write_block(block(0, 5))
    w.flush_if_due()
    assert os.path.getsize(path) == size, "flushed before it was due"
    written = time.monotonic()

    def flushed() -> bool:
        w.flush_if_due()
        return os.path.getsize(path) > size
    wait_until(flushed, 5, "the due samples handed to the OS")
    assert time.monotonic() - written >= 0.2 * 0.5  # not before half the interval (XML), 0.8 (MCAP)
    w.close()
    assert len(load(path).streams[STREAM].seq) == 5
