"""The XML recording format: exact round trips, schema validity, and recovery
from truncation, garbage and a writer killed mid-run."""

from __future__ import annotations

import os
import re
import select
import shutil
import signal
import subprocess
import sys
import textwrap
import time

import numpy as np
import pytest
from hypothesis import HealthCheck, assume, given, settings
from hypothesis import strategies as st
from hypothesis.extra import numpy as hnp

from acq_common.errors import CorruptRecordingError, FormatError, TruncatedRecordingError
from acq_synthetic.signals import SignalSource, sample_times
from formats import catalog, detect_format, open_reader
from formats.frames import Frame, FrameBlock
from formats.meta import ClockRecord, Header
from formats.xml.reader import BLOCK_SAMPLES, XmlReader
from formats.xml.validate import schema_path, validate
from formats.xml.writer import XmlWriter

T0 = 1_765_664_808_000_000_000
XMLLINT = shutil.which("xmllint")


# -- helpers -------------------------------------------------------------------------
def special_values(spec: catalog.StreamSpec) -> np.ndarray:
    """A few samples holding the extreme values of the stream's dtype."""
    out = spec.empty(4).reshape(4, -1)
    if spec.dtype.kind == "u":
        info = np.iinfo(spec.dtype)
        out[0], out[1] = info.min, info.max
        out[2] = np.arange(spec.width) % (int(info.max) + 1)
        out[3] = (info.max - np.arange(spec.width)) % (int(info.max) + 1)
    else:
        fin = np.finfo(spec.dtype)
        pool = np.array([np.nan, np.inf, -np.inf, -0.0, 0.0, fin.max, -fin.max, fin.tiny,
                         fin.smallest_subnormal, 1 / 3, -123.456, 1e-30], dtype=spec.dtype)
        out[:] = np.resize(pool, out.shape)
        out[1] = np.resize(pool[::-1], spec.width)
    return out.reshape(4, *spec.shape)


def synth_blocks(device: str, n: int, chunk: int = 50, streams=None) -> list[FrameBlock]:
    """Interleaved blocks of every stream of ``device`` from the synthetic source."""
    src = SignalSource(device)
    specs = [catalog.stream(s) for s in streams] if streams else list(catalog.device_streams(device))
    blocks = []
    for start in range(0, n, chunk):
        for spec in specs:
            count = min(chunk, n - start)
            t = sample_times(spec.rate_hz, start, count)
            blocks.append(FrameBlock(spec.name, T0 + (t * 1e9).astype(np.int64),
                                     np.arange(start, start + count), src.block(spec.name, t)))
    return blocks


def write_file(path, device, blocks, *, clock_every: int = 0, header_streams=None) -> Header:
    names = header_streams or [s.name for s in catalog.device_streams(device)]
    header = Header(device, names, client_id="c1", session_id="s1", run_id="r1",
                    device_info={"model": "test", "serial": "SN<1>&\"2\""}, config={"rate": 100, "list": [1, 2]})
    with XmlWriter(path, header) as w:
        for i, b in enumerate(blocks):
            w.write_block(b)
            if clock_every and i % clock_every == 0:
                w.add_clock(ClockRecord("offset", int(b.t_ns[0]), offset_ns=-5 - i, delay_ns=100, error_ns=50,
                                        fields={"probe": i}))
    return header


def by_stream(blocks) -> dict[str, FrameBlock]:
    """Concatenate blocks per stream."""
    parts: dict[str, list[FrameBlock]] = {}
    for b in blocks:
        parts.setdefault(b.stream, []).append(b)
    return {k: FrameBlock(k, np.concatenate([b.t_ns for b in v]), np.concatenate([b.seq for b in v]),
                          np.concatenate([b.values for b in v])) for k, v in parts.items()}


def same_values(a: np.ndarray, b: np.ndarray) -> bool:
    """Exact equality; for floats bit for bit, with every NaN counting as NaN."""
    if a.shape != b.shape or a.dtype != b.dtype:
        return False
    if a.dtype.kind == "f":
        nan_a, nan_b = np.isnan(a), np.isnan(b)
        bits = a.view(np.uint32) == b.view(np.uint32)
        return bool(np.array_equal(nan_a, nan_b) and np.all(bits | nan_a))
    return bool(np.array_equal(a, b))


def assert_same(got: FrameBlock, want: FrameBlock) -> None:
    assert got.stream == want.stream
    np.testing.assert_array_equal(got.t_ns, want.t_ns)
    np.testing.assert_array_equal(got.seq, want.seq)
    assert same_values(got.values, want.values)


def read_all(path, strict=True) -> tuple[XmlReader, dict[str, FrameBlock]]:
    r = XmlReader(path, strict=strict)
    blocks = list(r.blocks())
    return r, by_stream(blocks)


def problem_lines(problems: list[str]) -> set[int]:
    """Every line number the problems name ("line 5", "lines 7-9")."""
    out = set()
    for p in problems:
        for a, b in re.findall(r"lines? (\d+)(?:-(\d+))?", p):
            out |= set(range(int(a), int(b or a) + 1))
    return out


def sample_lines(data: bytes) -> list[tuple[int, int, int]]:
    """(line number, start offset, end offset without newline) of every sample line."""
    out, pos = [], 0
    for i, line in enumerate(data.split(b"\n"), start=1):
        if line.startswith(b"<s "):
            out.append((i, pos, pos + len(line)))
        pos += len(line) + 1
    return out


# -- round trips ------------------------------------------------------------------------
@pytest.mark.parametrize("name", sorted(catalog.STREAMS))
def test_round_trip_every_catalog_stream(tmp_path, name):
    spec = catalog.stream(name)
    blocks = synth_blocks(spec.device, 300, streams=[name])
    extremes = special_values(spec)
    blocks.append(FrameBlock(name, [-(2**63), 2**63 - 1, 0, -1], [2**63 - 1, -(2**63), 0, 7], extremes))
    path = tmp_path / "rt.xml"
    header = write_file(path, spec.device, blocks, clock_every=3, header_streams=[name])
    r, got = read_all(path)
    assert_same(got[name], by_stream(blocks)[name])
    assert r.header.to_dict() == header.to_dict()
    assert r.problems == []
    assert r.footer.closed == "clean" and r.footer.streams[name].count == 304
    assert [c.fields["probe"] for c in r.clock] == list(range(0, len(blocks), 3))
    assert r.clock[1].offset_ns == -8 and r.clock[1].error_ns == 50


@st.composite
def frames_of(draw, name: str):
    spec = catalog.stream(name)
    elements = st.floats(width=32, allow_nan=True) if spec.dtype.kind == "f" else None
    values = draw(hnp.arrays(spec.dtype, (draw(st.integers(0, 20)), *spec.shape), elements=elements))
    ints = st.integers(-(2**63), 2**63 - 1)
    n = len(values)
    return FrameBlock(name, draw(st.lists(ints, min_size=n, max_size=n)), draw(st.lists(ints, min_size=n, max_size=n)),
                      values)


@pytest.mark.parametrize("name", sorted(catalog.STREAMS))
@settings(max_examples=25, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(data=st.data())
def test_round_trip_generated_frames(tmp_path, name, data):
    blocks = data.draw(st.lists(frames_of(name), min_size=1, max_size=4))
    path = tmp_path / "gen.xml"
    header = Header(catalog.stream(name).device, [name])
    with XmlWriter(path, header) as w:
        for b in blocks:
            if len(b) and data.draw(st.booleans()):
                for f in b.frames():
                    w.write(Frame(f.stream, f.t_ns, f.seq, f.values))
            else:
                w.write_block(b)
    r, got = read_all(path)
    want = by_stream(blocks)[name]
    if len(want):
        assert_same(got[name], want)
        stats = r.footer.streams[name]
        assert (stats.count, stats.first_t_ns, stats.last_t_ns) == (len(want), want.t_ns[0], want.t_ns[-1])
    else:
        assert name not in got and name not in r.footer.streams


xml_text = st.text(st.characters(blacklist_categories=("Cs",), blacklist_characters="\x00\ufffe\uffff",
                                 codec="utf-8").filter(lambda c: c in "\t\n\r" or ord(c) >= 32))


@settings(max_examples=60, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(info=st.dictionaries(xml_text, xml_text, max_size=4), text=st.text(max_size=30), ids=st.lists(xml_text, min_size=3, max_size=3))
def test_header_metadata_round_trip(tmp_path, info, text, ids):
    config = {"text": text, "nested": {"a": [1, 2.5, None, True]}, text: 1}
    header = Header("cyberglove", ["cyberglove/joints"], client_id=ids[0], session_id=ids[1], run_id=ids[2],
                    device_info=info, config=config)
    path = tmp_path / "meta.xml"
    with XmlWriter(path, header) as w:
        w.add_clock(ClockRecord("ntp", 5, phase="prepare", fields={"text": text, "leap": 0}))
        w.close(closed="aborted", reason=ids[0], dropped=3, parse_errors=2)
    r, _ = read_all(path)
    assert r.header.to_dict() == header.to_dict()
    assert r.clock == [ClockRecord("ntp", 5, phase="prepare", fields={"text": text, "leap": 0})]
    assert (r.footer.closed, r.footer.reason, r.footer.dropped, r.footer.parse_errors) == ("aborted", ids[0], 3, 2)


def test_blocks_group_interleaved_streams(tmp_path, monkeypatch):
    assert BLOCK_SAMPLES == 4096
    monkeypatch.setattr("formats.xml.reader.BLOCK_SAMPLES", 100)  # the same logic on a smaller file
    blocks = synth_blocks("polhemus", 250, chunk=1)  # pose and counters alternate line by line
    path = tmp_path / "p.xml"
    write_file(path, "polhemus", blocks)
    r, got = read_all(path)
    assert [len(b) for b in XmlReader(path).blocks()] == [100, 100, 100, 100, 50, 50]
    for name, want in by_stream(blocks).items():
        assert_same(got[name], want)


def test_flush_makes_samples_readable_while_writing(tmp_path):
    path = tmp_path / "live.xml"
    blocks = synth_blocks("tekscan", 20)
    w = XmlWriter(path, Header("tekscan", ["tekscan/pressure"]), flush_interval_s=3600)
    try:
        w.write_block(blocks[0])
        r, got = read_all(path, strict=False)
        assert "tekscan/pressure" not in got  # still in the writer's buffer
        w.flush()
        r, got = read_all(path, strict=False)
        assert_same(got["tekscan/pressure"], blocks[0])
        assert any("without a footer" in p for p in r.problems)
    finally:
        w.close()


def test_background_flush_when_samples_stop(tmp_path):
    path = tmp_path / "idle.xml"
    block = synth_blocks("cyberglove", 5)[0]
    with XmlWriter(path, Header("cyberglove", ["cyberglove/joints"]), flush_interval_s=0.2) as w:
        w.write_block(block)  # then nothing more is written
        deadline = time.monotonic() + 10
        got: dict[str, FrameBlock] = {}
        while "cyberglove/joints" not in got and time.monotonic() < deadline:
            # poll the file like a live viewer; bounded by the deadline, not a fixed sleep
            _, got = read_all(path, strict=False)
        assert_same(got["cyberglove/joints"], block)


@pytest.mark.skipif(not os.path.exists("/dev/full"), reason="needs /dev/full (a device that is always full)")
def test_full_disk_is_a_clear_error():
    with pytest.raises(FormatError, match=r"/dev/full: write failed: No space left on device"):
        XmlWriter("/dev/full", Header("rubik", ["rubik/accel"]))


MEASURE_RSS = textwrap.dedent("""
    import resource, sys
    from formats.xml.reader import XmlReader
    reader = XmlReader(sys.argv[1])
    base = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
    frames = sum(len(b) for b in reader.blocks())
    print(frames, resource.getrusage(resource.RUSAGE_SELF).ru_maxrss - base)
""")


def test_reading_streams_with_bounded_memory(tmp_path):
    """Memory grows with the block size, not the file: 4x the file costs (almost) nothing more."""
    block = synth_blocks("tekscan", 2000, chunk=2000)[0]
    growth = []
    for repeats in (5, 20):
        path = tmp_path / f"big{repeats}.xml"
        with XmlWriter(path, Header("tekscan", ["tekscan/pressure"])) as w:
            for r in range(repeats):
                w.write_block(FrameBlock(block.stream, block.t_ns + r * 10**10, block.seq + r * 2000, block.values))
        out = subprocess.run([sys.executable, "-c", MEASURE_RSS, str(path)], capture_output=True, text=True,
                             timeout=120, check=True).stdout.split()
        assert int(out[0]) == repeats * 2000
        growth.append(int(out[1]) * 1024)
        size = os.path.getsize(path)
    assert size > 40e6
    assert growth[1] - growth[0] < size / 8, (growth, size)


def test_content_detection_and_open_reader(tmp_path):
    path = tmp_path / "noext"
    write_file(path, "rubik", synth_blocks("rubik", 10))
    assert detect_format(path) == "xml"
    with open_reader(path) as r:
        assert isinstance(r, XmlReader)
        assert r.load().streams["rubik/accel"].values.shape == (10, 6, 3)


def test_free_form_layout_is_read(tmp_path):
    """Indented lines, attributes in another order, single quotes, unpadded numbers
    (as another program would write them: without this writer's checksum lines)."""
    spec = catalog.stream("sensing_can/accel")
    blocks = synth_blocks("sensing_can", 3, streams=[spec.name])
    path = tmp_path / "free.xml"
    write_file(path, "sensing_can", blocks, header_streams=[spec.name])
    want = by_stream(blocks)[spec.name]
    out, j = [], 0
    for line in open(path, "rb").read().split(b"\n"):
        if line.startswith(b"<sum "):
            continue
        if line.startswith(b"<s "):
            vals = b"  ".join(b"%d" % v for v in want.values[j].ravel().tolist())
            line = b"   <s q='%d' k = '0'  t=\"%d\">%s </s>  " % (want.seq[j], want.t_ns[j], vals)
            j += 1
        out.append(line)
    assert j == 3
    open(path, "wb").write(b"\n".join(out))
    _, got = read_all(path)
    assert_same(got[spec.name], want)


def test_block_decoder_checks_every_line_of_equal_length():
    """Lines of one length are decoded together; a line whose fields sit elsewhere must not be misread."""
    from formats.xml import block as xml_block

    spec = catalog.stream("cyberglove/joints")
    vals = np.arange(1, 23, dtype=np.uint8)
    body = b"".join(b" %3d" % v for v in vals.tolist())
    lines = [
        b'<s k="0" t="1765664808000000000" q="1">' + body + b"</s>\n",
        b'<s k="0" t="176566480800000000" q="12">' + body + b"</s>\n",  # same length, split moved
        b'<s k="0" t="1765664808000000002" q="3">' + body[:-4] + b"  x9</s>\n",  # bad value
        b'<s k="0" t="-1765664808000000" q="4">' + body + b"</s>\n",  # negative: the one-by-one path
        b'<s k="0" t="9999999999999999999" q="5">' + body + b"</s>\n",  # beyond int64
    ]
    t, q, values, ok, _ = xml_block.decode_lines(spec, lines)
    assert ok.tolist() == [True, True, False, True, False]
    assert t[ok].tolist() == [1765664808000000000, 176566480800000000, -1765664808000000]
    assert q[ok].tolist() == [1, 12, 4]
    assert (values[ok] == vals).all()


# -- schema ---------------------------------------------------------------------------------
def device_file(tmp_path, device) -> str:
    path = str(tmp_path / f"{device}.xml")
    blocks = synth_blocks(device, 120)
    specs = catalog.device_streams(device)
    blocks += [FrameBlock(s.name, [T0] * 4, [1, 2, 3, 4], special_values(s)) for s in specs]
    write_file(path, device, blocks, clock_every=4)
    return path


@pytest.mark.skipif(XMLLINT is None, reason="xmllint (libxml2-utils) is not installed")
@pytest.mark.parametrize("device", catalog.DEVICES)
def test_xmllint_accepts_every_device_file(tmp_path, device):
    path = device_file(tmp_path, device)
    res = subprocess.run([XMLLINT, "--schema", schema_path(), path, "--noout"], capture_output=True, text=True,
                         timeout=60)
    assert res.returncode == 0, res.stderr
    assert "validates" in res.stderr
    assert validate(path) == []


@pytest.mark.skipif(XMLLINT is None, reason="xmllint (libxml2-utils) is not installed")
@pytest.mark.parametrize("damage, needle", [
    (lambda s: s.replace(b'<s k="0"', b'<s k="7"', 1), "keyref"),
    (lambda s: re.sub(rb'(<s k="1"[^>]*>) *\d+', rb"\1 abc", s, count=1), "abc"),
    (lambda s: s.replace(b'closed="clean"', b'closed="sort of"'), "closed"),
    (lambda s: s.replace(b'device="rubik"', b'device="toaster"'), "device"),
])
def test_schema_rejects_invalid_files(tmp_path, damage, needle):
    path = device_file(tmp_path, "rubik")
    data = open(path, "rb").read()
    bad = damage(data)
    assert bad != data
    open(path, "wb").write(bad)
    res = subprocess.run([XMLLINT, "--schema", schema_path(), path, "--noout"], capture_output=True, text=True,
                         timeout=60)
    assert res.returncode != 0
    problems = validate(path)
    assert problems and any(needle in p for p in problems), problems
    assert all(re.match(rf"{re.escape(path)}:\d+: ", p) for p in problems)


@pytest.mark.skipif(XMLLINT is None, reason="xmllint (libxml2-utils) is not installed")
def test_file_reformatted_by_xmllint_reads_the_same(tmp_path):
    path = device_file(tmp_path, "polhemus")
    pretty = tmp_path / "pretty.xml"
    with open(pretty, "wb") as out:
        subprocess.run([XMLLINT, "--format", path], stdout=out, check=True, timeout=60)
    assert open(pretty, "rb").read() != open(path, "rb").read()
    a, b = XmlReader(path).load(), XmlReader(pretty).load()
    assert b.problems == [] and b.header == a.header and b.clock == a.clock and b.footer == a.footer
    for name, s in a.streams.items():
        assert_same(FrameBlock(name, b.streams[name].t_ns, b.streams[name].seq, b.streams[name].values),
                    FrameBlock(name, s.t_ns, s.seq, s.values))


def test_validate_reports_not_well_formed(tmp_path):
    path = device_file(tmp_path, "cyberglove")
    data = open(path, "rb").read()
    open(path, "wb").write(data[: len(data) // 2])
    problems = validate(path)
    assert len(problems) == 1 and "not well-formed" in problems[0] and re.search(r"\.xml:\d+:", problems[0])


def test_schema_lists_catalog_devices_and_dtypes():
    xsd = open(schema_path()).read()
    block = xsd.split('name="Device"')[1].split("</xs:simpleType>")[0]
    assert re.findall(r'value="([^"]+)"', block) == list(catalog.DEVICES + catalog.SOURCE_DEVICES)
    dtypes = xsd.split('name="Dtype"')[1].split("</xs:simpleType>")[0]
    assert {s.dtype.name for s in catalog.STREAMS.values()} <= set(re.findall(r'value="([^"]+)"', dtypes))
    from formats.source_streams import DTYPES

    assert set(DTYPES) <= set(re.findall(r'value="([^"]+)"', dtypes))


# -- truncation -------------------------------------------------------------------------------
@pytest.fixture(scope="module")
def rubik_file(tmp_path_factory):
    path = tmp_path_factory.mktemp("trunc") / "full.xml"
    blocks = synth_blocks("rubik", 400, chunk=7)
    write_file(path, "rubik", blocks, clock_every=5)
    return path, open(path, "rb").read(), by_stream(blocks)


def cut_points(data: bytes) -> list[int]:
    header_end = data.index(b"</header>\n") + len(b"</header>\n")
    footer = data.index(b"<footer")
    lines = sample_lines(data)
    rng = np.random.default_rng(3)
    points = {header_end, header_end + 3, footer, footer + 20, len(data) - 5, len(data) - 2}
    for _, start, end in (lines[0], lines[1], lines[len(lines) // 2], lines[-1]):
        points |= {start, start + 1, end - 1, end, end + 1}
    points |= set(rng.integers(header_end, len(data) - 1, size=30).tolist())
    return sorted(points)


def expected_prefix(data: bytes, cut: int, full: dict[str, FrameBlock]) -> dict[str, int]:
    """Per stream, how many samples lie on lines complete (up to '</s>') within ``cut`` bytes."""
    counts = {k: 0 for k in full}
    names = {b'"0"': "rubik/taxels", b'"1"': "rubik/accel"}
    for _, start, end in sample_lines(data):
        if end <= cut:
            counts[names[data[start + 5: start + 8]]] += 1
    return counts


def test_truncation_at_many_cut_points(tmp_path, rubik_file):
    _, data, full = rubik_file
    path = tmp_path / "cut.xml"
    for cut in cut_points(data):
        open(path, "wb").write(data[:cut])
        with pytest.raises(TruncatedRecordingError) as info:
            list(XmlReader(path).blocks())
        msg = str(info.value)
        assert str(path) in msg and re.search(r"at line \d+: truncated recording", msg), msg
        assert info.value.where == "line" and info.value.position == data[:cut].count(b"\n") + (
            0 if data[:cut].endswith(b"\n") else 1)

        r, got = read_all(path, strict=False)
        want = expected_prefix(data, cut, full)
        for name, n in want.items():
            if n == 0:
                assert name not in got, cut
                continue
            part = full[name]
            assert_same(got[name], FrameBlock(name, part.t_ns[:n], part.seq[:n], part.values[:n]))
        assert len(r.problems) == 1 and "truncated recording" in r.problems[0], (cut, r.problems)
        assert r.footer is None or cut > data.index(b"</footer>")


def test_missing_footer_before_end_tag(tmp_path, rubik_file):
    _, data, full = rubik_file
    path = tmp_path / "nofooter.xml"
    open(path, "wb").write(data[: data.index(b"<footer")] + b"</recording>\n")
    with pytest.raises(TruncatedRecordingError, match="file ends without a footer"):
        list(XmlReader(path).blocks())
    r, got = read_all(path, strict=False)
    assert r.footer is None and len(r.problems) == 1
    for name, want in full.items():
        assert_same(got[name], want)


def test_truncation_inside_header(tmp_path, rubik_file):
    _, data, _ = rubik_file
    path = tmp_path / "cut.xml"
    for cut in (0, 10, 60, data.index(b"<streams>"), data.index(b"</header>") + 3):
        open(path, "wb").write(data[:cut])
        for strict in (True, False):
            with pytest.raises(TruncatedRecordingError, match=rf"{re.escape(str(path))} at line \d+: file"):
                XmlReader(path, strict=strict)


# -- garbage -----------------------------------------------------------------------------------
GARBAGE = [
    b"\x00\x01\xff\xfe binary junk \x80\x81\n",
    b"random text that is not xml\nand more lines\n\n",
    b'<s k="0" t="1765664808000000000" q="5">  12  34\n',  # cut sample, newline after it
    b'<s k="9" t="1" q="2"> 1 2 3</s>\n',  # unknown stream id
    b"<clock kind=\"ntp\" t_ns=\"1\" phase=\"run\">{\"a\": </clck>\n",
]


@pytest.mark.parametrize("garbage", GARBAGE)
def test_garbage_between_lines(tmp_path, rubik_file, garbage):
    _, data, full = rubik_file
    lines = sample_lines(data)
    lineno, start, _ = lines[len(lines) // 3]
    path = tmp_path / "g.xml"
    open(path, "wb").write(data[:start] + garbage + data[start:])
    with pytest.raises(CorruptRecordingError) as info:
        list(XmlReader(path).blocks())
    assert not isinstance(info.value, TruncatedRecordingError)
    assert f"{path} at line {lineno}:" in str(info.value)

    r, got = read_all(path, strict=False)
    for name, want in full.items():
        assert_same(got[name], want)
    assert r.footer is not None and r.footer.closed == "clean"
    n_bad = garbage.count(b"\n") - garbage.count(b"\n\n")
    assert r.problems and all(p.startswith(f"{path}: line") for p in r.problems)
    assert re.search(rf"lines? {lineno}\b", r.problems[0]) and len(r.problems) <= n_bad


def test_damaged_values_drop_only_that_sample(tmp_path, rubik_file):
    _, data, full = rubik_file
    lines = sample_lines(data)
    victims = [lines[10], lines[11], lines[200]]
    damaged = bytearray(data)
    for (_, start, end), junk in zip(victims, (b"x", b"9999999", b"\xff")):
        payload = data.index(b">", start) + 1
        damaged[payload + 3: payload + 3 + len(junk)] = junk  # same length, values garbled or >4095
    path = tmp_path / "d.xml"
    open(path, "wb").write(bytes(damaged))
    lost = {v[0] for v in victims}
    with pytest.raises(CorruptRecordingError, match=r"at line \d+: damaged rubik/") as info:
        list(XmlReader(path).blocks())
    assert info.value.position in lost
    r, got = read_all(path, strict=False)
    names = {b'"0"': "rubik/taxels", b'"1"': "rubik/accel"}
    keep: dict[str, list[bool]] = {k: [] for k in full}
    for ln, start, _ in lines:
        keep[names[data[start + 5: start + 8]]].append(ln not in lost)
    for name, want in full.items():
        m = np.array(keep[name])
        assert_same(got[name], FrameBlock(name, want.t_ns[m], want.seq[m], want.values[m]))
    assert problem_lines(r.problems) == lost


@settings(max_examples=40, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(where=st.floats(0, 1), garbage=st.binary(min_size=1, max_size=200))
def test_any_garbage_between_lines_keeps_every_sample(tmp_path, rubik_file, where, garbage):
    assume(not any(tag in garbage for tag in (b"<s", b"<clock", b"<footer", b"</recording>", b"<!--")))
    _, data, full = rubik_file
    lines = sample_lines(data)
    _, start, _ = lines[int(where * (len(lines) - 1))]
    path = tmp_path / "h.xml"
    open(path, "wb").write(data[:start] + garbage + b"\n" + data[start:])
    r, got = read_all(path, strict=False)
    for name, want in full.items():
        assert_same(got[name], want)
    assert bool(r.problems) == bool(garbage.strip())


@settings(max_examples=60, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(flips=st.lists(st.tuples(st.floats(0, 1, exclude_max=True), st.integers(0, 255)), min_size=1, max_size=6))
def test_random_byte_damage_keeps_every_untouched_sample(tmp_path, rubik_file, flips):
    _, data, full = rubik_file
    body = data.index(b"</header>\n") + len(b"</header>\n")
    damaged = bytearray(data)
    for where, value in flips:
        damaged[body + int(where * (len(data) - body))] = value
    touched = {i for i, (a, b) in enumerate(zip(data, damaged)) if a != b}
    path = tmp_path / "flip.xml"
    open(path, "wb").write(bytes(damaged))
    r, got = read_all(path, strict=False)  # never raises: the header is intact
    have = {(name, int(t), int(q), b.values[i].tobytes())
            for name, b in got.items() for i, (t, q) in enumerate(zip(b.t_ns, b.seq))}
    names = {b'"0"': "rubik/taxels", b'"1"': "rubik/accel"}
    counts = {k: 0 for k in full}
    for _, start, end in sample_lines(data):
        name = names[data[start + 5: start + 8]]
        j = counts[name]
        counts[name] += 1
        if not any(start - 1 <= p <= end for p in touched):  # the line and the newlines around it are intact
            want = full[name]
            assert (name, int(want.t_ns[j]), int(want.seq[j]), want.values[j].tobytes()) in have
    assert sum(len(b) for b in got.values()) <= sum(counts.values())


def test_overlong_garbage_line_is_skipped(tmp_path, rubik_file):
    _, data, full = rubik_file
    lines = sample_lines(data)
    lineno, start, _ = lines[100]
    path = tmp_path / "long.xml"
    open(path, "wb").write(data[:start] + b"z" * (9 << 20) + b"\n" + data[start:])
    with pytest.raises(CorruptRecordingError, match=rf"at line {lineno}: line longer than"):
        list(XmlReader(path).blocks())
    r, got = read_all(path, strict=False)
    for name, want in full.items():
        assert_same(got[name], want)
    assert len(r.problems) == 1 and f"line {lineno}: skipped (line longer than" in r.problems[0]


@pytest.mark.parametrize("content", [b"\x89MCAP0\r\n" + bytes(range(256)) * 40, b"plain text\nfile\n", b"\x00" * (5 << 20)])
def test_not_a_recording_is_a_clear_error(tmp_path, content):
    path = tmp_path / "other.xml"
    open(path, "wb").write(content)
    with pytest.raises(CorruptRecordingError, match=rf"{re.escape(str(path))} at line \d+: not an XML recording"):
        XmlReader(path, strict=False)


def test_garbage_in_header_is_an_error_in_both_modes(tmp_path, rubik_file):
    _, data, _ = rubik_file
    at = data.index(b"<streams>")
    path = tmp_path / "hg.xml"
    open(path, "wb").write(data[:at] + b"<<junk\x00>\n" + data[at:])
    for strict in (True, False):
        with pytest.raises(CorruptRecordingError, match=rf"{re.escape(str(path))} at line \d+: damaged header"):
            XmlReader(path, strict=strict)


def test_newer_minor_version_elements_are_ignored(tmp_path, rubik_file):
    _, data, full = rubik_file
    start = sample_lines(data)[50][1]
    extra = b'<marker t_ns="1" label="cue"/>\n'
    path = tmp_path / "minor.xml"
    open(path, "wb").write(data[:start] + extra + data[start:])
    with pytest.raises(CorruptRecordingError, match="not a sample, clock record or footer"):
        list(XmlReader(path).blocks())  # unknown in 1.2 itself
    newer = re.sub(rb'<sum n="\d+" crc="[0-9a-f]{8}"/>\n', b"", data[:start] + extra + data[start:])  # unsealed
    open(path, "wb").write(newer.replace(b'version="1.2">', b'version="1.7">', 1))
    r, got = read_all(path)
    assert r.problems == [] and r.header.format_version == "1.7"
    for name, want in full.items():
        assert_same(got[name], want)


def test_wrong_version_and_layout_mismatch_are_clear_errors(tmp_path, rubik_file):
    _, data, _ = rubik_file
    path = tmp_path / "v.xml"
    open(path, "wb").write(data.replace(b'version="1.2">', b'version="2.0">', 1))
    with pytest.raises(FormatError, match=r"version '2.0' is not supported"):
        XmlReader(path)
    open(path, "wb").write(data.replace(b'dtype="uint16" shape="6 9"', b'dtype="uint8" shape="6 9"', 1))
    with pytest.raises(FormatError, match=r"rubik/taxels declared as uint8 \(6, 9\), but the catalog says uint16"):
        XmlReader(path)


# -- crash safety --------------------------------------------------------------------------------
WRITER = textwrap.dedent("""
    import sys, time
    import numpy as np
    from formats.frames import FrameBlock
    from formats.meta import Header
    from formats.xml.writer import XmlWriter

    from formats.catalog import stream

    path, spec, interval = sys.argv[1], stream(sys.argv[2]), float(sys.argv[3])
    rate = spec.rate_hz
    w = XmlWriter(path, Header(spec.device, [spec.name]), flush_interval_s=interval)
    seq, start = 0, time.monotonic()
    while True:
        due = int((time.monotonic() - start) * rate) + 1  # samples the device has produced by now
        if due > seq:
            n = due - seq
            s = np.arange(seq, due)
            t_ns = np.full(n, time.time_ns(), dtype=np.int64) - ((due - 1 - s) * 1e9 / rate).astype(np.int64)
            values = (s[:, None] * 7 + np.arange(spec.width)[None, :]) % 254 + 1
            w.write_block(FrameBlock(spec.name, t_ns, s, values))
            seq = due
            print(seq, flush=True)
        time.sleep(0.5 / rate)  # the device's pace, not a wait for the test
""")


# Tekscan with the default interval; the glove's trickle (the 1 MiB buffer would take
# minutes to fill) is flushed by time alone, killed off the flush beat.
@pytest.mark.parametrize("name, interval, run_s", [("tekscan/pressure", 1.0, 3.2), ("cyberglove/joints", 0.5, 2.6)])
def test_sigkill_leaves_every_sample_older_than_the_flush_interval(tmp_path, name, interval, run_s):
    spec = catalog.stream(name)
    path = tmp_path / "killed.xml"
    repo = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
    proc = subprocess.Popen([sys.executable, "-c", WRITER, str(path), name, str(interval)], stdout=subprocess.PIPE, cwd=repo,
                            env={**os.environ, "PYTHONPATH": repo})
    try:
        written, deadline = 0, time.monotonic() + 60
        while written < run_s * spec.rate_hz:
            ready, _, _ = select.select([proc.stdout], [], [], max(0.0, deadline - time.monotonic()))
            line = proc.stdout.readline() if ready else b""
            assert line, f"writer stopped or stalled after {written} samples (exit {proc.poll()})"
            written = int(line)
        kill_ns = time.time_ns()
        os.kill(proc.pid, signal.SIGKILL)
        proc.wait(timeout=10)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait(timeout=10)
        proc.stdout.close()
    assert proc.returncode == -signal.SIGKILL

    with pytest.raises(TruncatedRecordingError):
        list(XmlReader(path).blocks())
    r, got = read_all(path, strict=False)
    block = got[name]
    n = len(block)
    np.testing.assert_array_equal(block.seq, np.arange(n))  # nothing missing in between
    assert block.t_ns[-1] >= kill_ns - interval * 1e9, (n, written, (kill_ns - block.t_ns[-1]) / 1e9)
    want = (np.arange(n)[:, None] * 7 + np.arange(spec.width)[None, :]) % 254 + 1
    np.testing.assert_array_equal(block.values, want)
    assert r.footer is None and any("truncated recording" in p for p in r.problems)


def test_a_full_disk_leaves_whole_lines_and_room_for_the_footer(tmp_path):
    """A write that fails part way is rolled back to the last whole line; the footer then fits."""

    from formats.xml.reader import XmlReader

    path = tmp_path / "full.xml"
    script = f"""
import resource, signal, numpy as np
from formats import Header, FrameBlock
from acq_common.errors import FormatError
from formats.xml.writer import XmlWriter
signal.signal(signal.SIGXFSZ, signal.SIG_IGN)
w = XmlWriter({str(path)!r}, Header(device="tekscan", streams=["tekscan/pressure"]))
w.flush()
import os
resource.setrlimit(resource.RLIMIT_FSIZE, (os.path.getsize({str(path)!r}) + 200_000, resource.RLIM_INFINITY))
n = 0
try:
    for k in range(1000):
        w.write_block(FrameBlock("tekscan/pressure", np.arange(n, n + 64) * 2_000_000, np.arange(n, n + 64),
                                 np.full((64, 361), k % 256, np.uint8)))
        n += 64
        w.flush()
except FormatError as exc:
    print("ERROR", exc)
w.close(closed="disk_full", reason="no space")
print("CLOSED")
"""
    import subprocess
    import sys

    res = subprocess.run([sys.executable, "-c", script], capture_output=True, text=True, timeout=60)
    assert "ERROR" in res.stdout and "CLOSED" in res.stdout, res.stdout + res.stderr
    assert "File too large" in res.stdout or "No space" in res.stdout
    rec = XmlReader(path).load()  # strict: whole lines and a footer
    assert rec.footer.closed == "disk_full"
    seq = rec.streams["tekscan/pressure"].seq
    assert len(seq) > 0 and (seq == np.arange(len(seq))).all()
