"""The XML reader's run path (equal sample lines decoded as one array, checksummed in one call)
gives exactly what its line loop gives: samples, problems, damaged blocks, clock records, events,
footer, and in strict mode the same error at the same line, on whole files and damaged ones."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from acq_common.errors import CorruptRecordingError
from formats import catalog
from formats.base import RecordingReader
from formats.frames import FrameBlock
from formats.meta import ClockRecord, Event, Header
from formats.xml import block as xml_block
from formats.xml.reader import XmlReader
from formats.xml.writer import XmlWriter

T0 = 1_765_664_808_000_000_000


class LineLoopReader(XmlReader):
    """The reference: every line through the line loop (and its blocks concatenated)."""

    _runs = False


def write_mixed(path, device: str, chunks: list[int], seed: int = 0) -> None:
    """Blocks of every stream of ``device`` in turns of ``chunks`` samples, clock records and events between."""
    rng = np.random.default_rng(seed)
    specs = list(catalog.device_streams(device))
    header = Header(device, [s.name for s in specs], client_id="c1")
    done = {s.name: 0 for s in specs}
    with XmlWriter(path, header) as w:
        for i, n in enumerate(chunks):
            for spec in specs:
                k = done[spec.name]
                t = T0 + (np.arange(k, k + n) * 1e9 / spec.rate_hz).astype(np.int64)
                info = np.iinfo(spec.dtype) if spec.dtype.kind == "u" else None
                values = (rng.integers(0, int(info.max) + 1, (n, *spec.shape)).astype(spec.dtype) if info else
                          rng.normal(size=(n, *spec.shape)).astype(spec.dtype))
                w.write_block(FrameBlock(spec.name, t, np.arange(k, k + n) * 3 + 10**6 * (k > 40), values, t + 5))
                done[spec.name] += n
            if i % 3 == 1:
                w.add_clock(ClockRecord("offset", T0 + i, offset_ns=-5, delay_ns=100, error_ns=50, fields={"i": i}))
            if i % 4 == 2:
                w.add_event(Event(T0 + i, "note", text=f"note {i}"))
            w.flush()  # a checksum line between the blocks


def outcome(cls, path, strict: bool):
    """Everything a read gives, or the error it raises."""
    r = cls(path, strict=strict)
    try:
        rec = RecordingReader.load(r) if cls is LineLoopReader else r.load()  # the reference concatenates blocks
    except CorruptRecordingError as exc:
        return ("error", type(exc).__name__, str(exc), exc.position)
    streams = {k: (s.t_ns.tolist(), s.seq.tolist(), s.t_read_ns.tolist(), s.values.tobytes(), s.values.shape)
               for k, s in rec.streams.items()}
    return (streams, rec.problems, r.damaged_blocks, r.sealed_lines, rec.clock, rec.events, rec.footer)


def assert_same_reads(path) -> None:
    for strict in (False, True):
        want = outcome(LineLoopReader, path, strict)
        got = outcome(XmlReader, path, strict)
        assert got == want, strict


def sample_line_spans(data: bytes) -> list[tuple[int, int]]:
    """(start, end without newline) of every sample line."""
    out, pos = [], 0
    for line in data.split(b"\n"):
        if line.startswith(b"<s "):
            out.append((pos, pos + len(line)))
        pos += len(line) + 1
    return out


@pytest.fixture(scope="module")
def tekscan(tmp_path_factory):
    path = tmp_path_factory.mktemp("runs") / "tekscan.xml"
    write_mixed(path, "tekscan", [300, 1, 2, 700, 5, 64, 400])
    return path, path.read_bytes()


@pytest.fixture(scope="module")
def cube(tmp_path_factory):
    path = tmp_path_factory.mktemp("runs") / "rubik.xml"
    write_mixed(path, "rubik", [1, 3, 40, 2, 90, 7])
    return path, path.read_bytes()


def test_whole_files_read_the_same_and_mostly_as_runs(tmp_path, tekscan, cube, monkeypatch):
    for path, _ in (tekscan, cube):
        assert_same_reads(path)
    decoded = []
    original = xml_block.decode_run
    monkeypatch.setattr(xml_block, "decode_run", lambda rows, *a: decoded.append(len(rows)) or original(rows, *a))
    rec = XmlReader(tekscan[0]).load()
    assert sum(decoded) >= 0.95 * len(rec.streams["tekscan/pressure"])  # the run path did the work


def _damage(data: bytes, kind: str, rng: np.random.Generator) -> bytes:
    spans = sample_line_spans(data)
    start, end = spans[int(rng.integers(len(spans) // 4, len(spans) - 2))]
    line = data[start:end]
    values = line.index(b">") + 1
    if kind == "digit":  # still parses: only the checksum finds it
        at = start + values + 3
        return data[:at] + (b"1" if data[at:at + 1] != b"1" else b"2") + data[at + 1:]
    if kind == "over range":
        return data[:start + values] + b" 999" + data[start + values + 4:]
    if kind == "newline inside":  # same length, but two lines
        return data[:start + values + 1] + b"\n" + data[start + values + 2:]
    if kind == "garbage line":
        return data[:start] + b"\x00\xffjunk\n" + data[start:]
    if kind == "unpadded values":  # another valid spelling, same stream, inside a run
        text = b" ".join(line[values:-4].split())
        return data[:start] + line[:values] + text + b"</s>" + data[end:]
    if kind == "indented":
        return data[:start] + b"  " + data[start:]
    if kind == "no read time":
        head_end = line.index(b' r="')
        return data[:start] + line[:head_end] + line[line.index(b'">') + 1:] + data[end:]
    if kind == "line removed":
        return data[:start] + data[end + 1:]
    if kind == "cut":
        return data[:start + values + 10]
    if kind == "unknown id":
        return data[:start + 6] + b"7" + data[start + 7:]
    raise AssertionError(kind)


KINDS = ["digit", "over range", "newline inside", "garbage line", "unpadded values", "indented",
         "no read time", "line removed", "cut", "unknown id"]


@pytest.mark.parametrize("kind", KINDS)
@pytest.mark.parametrize("which", ["tekscan", "cube"])
def test_damaged_files_read_the_same(tmp_path, tekscan, cube, kind, which):
    _, data = tekscan if which == "tekscan" else cube
    path = tmp_path / "damaged.xml"
    for seed in range(3):
        path.write_bytes(_damage(data, kind, np.random.default_rng(seed)))
        assert_same_reads(path)


@settings(max_examples=40, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(kinds=st.lists(st.sampled_from(KINDS[:-2]), min_size=1, max_size=4), seed=st.integers(0, 2**16))
def test_several_damages_read_the_same_leniently(tmp_path, tekscan, kinds, seed):
    _, data = tekscan
    rng = np.random.default_rng(seed)
    for kind in kinds:
        data = _damage(data, kind, rng)
    path = tmp_path / "several.xml"
    path.write_bytes(data)
    assert outcome(XmlReader, path, False) == outcome(LineLoopReader, path, False)


def test_uint8_fields_decode_exactly_the_writers_text():
    """Every field ' ' + any 3 bytes (and a few other first bytes): exactly the 256 texts the
    writer writes decode, each to its value; everything else is flagged."""
    from formats.xml import codec

    for first in (0x20, 0x30, 0x00, 0x21):
        x = (np.arange(1 << 24, dtype=np.uint32) << 8) | first
        values, bad = codec.decode_u8_rows(x.view(np.uint8).reshape(-1, 4), 1)
        ok = np.flatnonzero(~bad)
        if first != 0x20:
            assert len(ok) == 0
            continue
        texts = [bytes(x[i : i + 1].view(np.uint8)) for i in ok.tolist()]
        assert sorted(texts) == sorted(b" %3d" % v for v in range(256))
        assert [int(t) for t in texts] == values[ok, 0].tolist()


def _decode_big(_=None) -> int:
    from formats.xml import codec

    text = np.frombuffer(b"  12" * 361, dtype=np.uint8)
    values, bad = codec.decode_u8_rows(np.tile(text, (1000, 1)), 361)  # large: two threads
    return int(values.sum()) if not bad.any() else -1


def test_decoding_in_two_threads_works_in_a_forked_child():
    import multiprocessing

    assert _decode_big() == 12 * 361 * 1000  # the helper thread exists now
    with multiprocessing.get_context("fork").Pool(1) as pool:
        assert pool.apply_async(_decode_big).get(timeout=60) == 12 * 361 * 1000


def test_more_samples_than_the_size_estimate_still_load(tmp_path, tekscan):
    """Lines in a shorter spelling than the writer's: more samples fit in the file than the
    arrays made for it hold; the rest is gathered as blocks."""
    _, data = tekscan
    lines = data.split(b"\n")
    out = []
    for i, line in enumerate(lines):
        if line.startswith(b"<sum "):
            continue
        if line.startswith(b"<s ") and i % 5:  # most samples as short as they can be
            head, _, rest = line.partition(b">")
            line = head.replace(b' r="', b' x="') + b">" + b" ".join(rest[:-4].split()[:361]) + b"</s>"
        out.append(line)
    path = tmp_path / "short.xml"
    path.write_bytes(b"\n".join(out))
    assert_same_reads(path)


def test_the_helper_thread_decodes_the_same_also_in_a_forked_child(monkeypatch):
    """Where it is used (three or more CPUs), the helper thread that shares large blocks gives
    the same values and flags as one thread, also after a fork."""
    import multiprocessing

    from formats.xml import codec

    rng = np.random.default_rng(3)
    vals = rng.integers(0, 256, (2000, 361)).astype(np.uint8)
    text = codec._int_table(3, 256).take(vals).view(np.uint8).reshape(2000, 4 * 361).copy()
    text[1234, 17] = ord("x")
    alone = codec.decode_u8_rows(text, 361)
    monkeypatch.setattr(codec, "_HELPER_CPUS", 1)
    calls = []
    helper = codec._helper
    monkeypatch.setattr(codec, "_helper", lambda: calls.append(1) or helper())
    shared = codec.decode_u8_rows(text, 361)
    assert calls  # the helper did take part
    assert np.array_equal(alone[1], shared[1]) and np.flatnonzero(shared[1]).tolist() == [1234]
    ok = ~shared[1]
    assert np.array_equal(shared[0][ok], vals[ok]) and np.array_equal(alone[0][ok], vals[ok])
    with multiprocessing.get_context("fork").Pool(1) as pool:
        assert pool.apply_async(_decode_big).get(timeout=60) == 12 * 361 * 1000


def _reseal(data: bytes) -> bytes:
    """``data`` with every checksum line recomputed over the lines as they now are (what
    another writer that seals its own bytes would write)."""
    from formats.xml import meta as xml_meta

    out, batch = [], []
    for line in data.splitlines(keepends=True):
        if line.startswith(b"<sum "):
            out.append(b"".join(batch) + xml_meta.seal(b"".join(batch)))
            batch = []
        else:
            batch.append(line)
    return b"".join(out) + b"".join(batch)


def _respell(line: bytes, how: str) -> bytes:
    """A sample line's uint8 values in another spelling of the same length."""
    head = line.index(b">") + 1
    tail = line.rindex(b"</s>")
    tokens = line[head:tail].split()
    if how == "left aligned":
        text = b"".join(b" %-3d" % int(t) for t in tokens)
    elif how == "zero padded":
        text = b"".join(b" %03d" % int(t) for t in tokens)
    else:  # single spaces, the rest of the width at the end
        text = b" " + b" ".join(tokens)
        text += b" " * (tail - head - len(text))
    assert len(text) == tail - head
    return line[:head] + text + line[tail:]


@pytest.mark.parametrize("how", ["left aligned", "zero padded", "single spaces"])
def test_other_spellings_sealed_by_their_writer_read_exactly(tmp_path, tekscan, how):
    """Lines of the writer's length in another spelling, with checksum lines that verify: a
    verified checksum says the bytes are unchanged, not that they are in this writer's layout,
    so the run path still checks every field; the samples are the writer's values, no problem."""
    path, data = tekscan
    want = XmlReader(path).load().streams["tekscan/pressure"]
    lines = [_respell(x, how) if x.startswith(b'<s k="0"') else x for x in data.splitlines(keepends=True)]
    other = tmp_path / "other.xml"
    other.write_bytes(_reseal(b"".join(lines)))
    assert_same_reads(other)
    reader = XmlReader(other)
    got = reader.load()
    assert got.problems == [] and reader.damaged_blocks == []
    written = XmlReader(path)
    written.load()
    assert reader.sealed_lines == written.sealed_lines  # every batch verified
    s = got.streams["tekscan/pressure"]
    assert np.array_equal(s.values, want.values) and np.array_equal(s.t_ns, want.t_ns)


def test_a_removed_checksum_line_and_a_changed_digit_in_a_sealed_run(tmp_path, tekscan):
    """Damage inside batches whose other lines are whole: a checksum line removed (the next
    one counts more lines than it sealed) and a digit changed in a run (still a valid sample:
    only the CRC finds it) read as in the line loop, and are reported."""
    _, data = tekscan
    sums = [i for i, line in enumerate(data.splitlines(keepends=True)) if line.startswith(b"<sum ")]
    lines = data.splitlines(keepends=True)
    del lines[sums[len(sums) // 2]]
    removed = tmp_path / "removed.xml"
    removed.write_bytes(b"".join(lines))
    assert_same_reads(removed)
    r = XmlReader(removed, strict=False)
    assert any("fail their checksum" in p and "lines where" in p for p in r.load().problems)

    start, _ = sample_line_spans(data)[800]  # inside the run of 700 samples
    at = data.index(b">", start) + 4  # the last digit of the first value
    digit = b"7" if data[at:at + 1] != b"7" else b"3"
    changed = tmp_path / "changed.xml"
    changed.write_bytes(data[:at] + digit + data[at + 1:])
    assert_same_reads(changed)
    r = XmlReader(changed, strict=False)
    assert any("CRC mismatch" in p for p in r.load().problems) and len(r.damaged_blocks) == 1
    with pytest.raises(CorruptRecordingError, match="fail their checksum"):
        XmlReader(changed).load()
