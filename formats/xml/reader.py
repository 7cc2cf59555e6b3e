"""The XML recording reader: the header parsed at once, the body streamed line by line.

Sample lines are decoded with numpy a block at a time; every seal (``<sum>``) is checked
against the lines before it, so a changed digit that still parses is found too. After a
crash or damage every intact line still reads (``strict=False``).
"""

from __future__ import annotations

import os
import zlib
from collections.abc import Iterator

import numpy as np
from lxml import etree

from acq_common.errors import CorruptRecordingError, FormatError, TruncatedRecordingError, UnknownStreamError
from formats.base import RecordingReader
from formats.catalog import StreamSpec, stream
from formats.crc import crc32 as fast_crc32
from formats.frames import FrameBlock
from formats.meta import FORMAT_VERSION, Header
from formats.recording import Recording

from . import block as xml_block
from . import codec as xml_codec
from . import meta as xml_meta
from .gather import Collector
from .lines import LineBuffer

BLOCK_SAMPLES = 4096
_MAX_HEADER_BYTES = 16 << 20
_MAX_LINE = 4 << 20  # far above any sample line (a Tekscan sample is about 1.5 kB)
_SNIPPET = 60

# where the body loop is: samples allowed, inside the footer, after it, after </recording>
_BODY, _FOOTER, _AFTER_FOOTER, _ENDED = "body", "footer", "after footer", "ended"


class _Pending:
    """Sample lines of one stream waiting to be decoded as a block."""

    __slots__ = ("spec", "raw", "lines", "runs")

    def __init__(self, spec: StreamSpec) -> None:
        self.spec = spec
        self.runs = xml_codec.field_width(spec.dtype) is not None  # fixed-width values: runs decode as arrays
        self.raw: list[bytes] = []
        self.lines: list[int] = []

    def take(self) -> tuple[list[bytes], list[int]]:
        out = (self.raw, self.lines)
        self.raw, self.lines = [], []
        return out


class XmlReader(RecordingReader):
    """Stream an XML recording out as frame blocks.

    The header is parsed at construction; ``blocks()`` reads the body line by
    line and decodes up to ``BLOCK_SAMPLES`` samples of a stream at once.
    Within a stream, samples come in file order. With ``strict=False``,
    damaged lines are skipped (and listed in ``problems``), and a cut file
    gives every complete sample.
    """

    format = "xml"
    _runs = True  # decode runs of equal sample lines as arrays (False: only the line loop, the reference)

    def __init__(self, path: str | os.PathLike, *, strict: bool = True) -> None:
        super().__init__(path, strict=strict)
        try:
            self._file = open(self.path, "rb")
        except OSError as exc:
            raise FormatError(f"{self.path}: cannot open: {exc.strerror}") from exc
        try:
            self._lineno = 0
            self._header, self._streams = self._read_header()
        except BaseException:
            self._file.close()
            raise
        self._skipped: tuple[int, int, str] | None = None
        self._skips: list[tuple[int, str]] = []
        self._read = False
        self._lines: LineBuffer | None = None
        self._collect: Collector | None = None  # load(): where the samples go
        self._run_pause = self._run_fails = 0  # run attempts to skip; runs that failed in a row
        self._cut = False
        self._state = _BODY
        self._footer_lines: list[bytes] = []
        self.sealed_lines = 0  # lines whose checksum was verified
        self.damaged_blocks: list[tuple[int, int]] = []  # (first, last) line of each block failing its checksum

    @property
    def header(self) -> Header:
        return self._header

    def close(self) -> None:
        if self._lines is not None:
            self._lines.close()
        self._file.close()

    # -- header -----------------------------------------------------------------
    def _read_header(self) -> tuple[Header, dict[bytes, _Pending]]:
        lines: list[bytes] = []
        size = 0
        while True:
            line = self._file.readline(_MAX_LINE)
            if not line:
                raise TruncatedRecordingError(
                    "file ends inside the header" if lines else "file is empty",
                    path=self.path, position=self._lineno, where="line",
                )
            self._lineno += 1
            lines.append(line)
            size += len(line)
            if b"</header>" in line:
                break
            if size > _MAX_HEADER_BYTES or (self._lineno <= 2 and not _looks_like_start(line)):
                raise CorruptRecordingError(
                    "not an XML recording (no <recording> root with a <header>)",
                    path=self.path, position=self._lineno, where="line",
                )
        self._seal_crc, self._seal_lines = xml_meta.canonical_crc(lines)
        self._seal_from = 1
        self._bad_count = 0
        try:
            root = etree.fromstring(b"".join(lines) + b"</recording>\n")
        except etree.XMLSyntaxError as exc:
            raise CorruptRecordingError(f"damaged header: {exc.msg}", path=self.path,
                                        position=exc.lineno, where="line") from exc
        self._check_root(root)
        try:
            header, declared = xml_meta.parse_header(root)
        except (ValueError, UnknownStreamError) as exc:
            raise CorruptRecordingError(f"invalid header: {exc}", path=self.path, position=1, where="line") from exc
        return header, self._stream_table(declared)

    def _check_root(self, root: etree._Element) -> None:
        if root.tag != "{%s}recording" % xml_meta.NAMESPACE:
            raise CorruptRecordingError(
                f"root element is {root.tag!r}, expected recording in namespace {xml_meta.NAMESPACE}",
                path=self.path, position=1, where="line",
            )
        version = root.get("version", "")
        major, _, minor = version.partition(".")
        if major != str(xml_meta.MAJOR_VERSION) or not minor.isdigit():
            raise FormatError(f"{self.path}: XML format version {version!r} is not supported "
                              f"(this reader reads {xml_meta.MAJOR_VERSION}.x)")
        self._newer_minor = int(minor) > int(FORMAT_VERSION.partition(".")[2])

    def _stream_table(self, declared) -> dict[bytes, _Pending]:
        table = {}
        for sid, name, dtype, shape in declared:
            try:
                spec = stream(name)
            except UnknownStreamError as exc:
                raise FormatError(f"{self.path}: {exc}") from exc
            if dtype != spec.dtype.name or shape != spec.shape:
                raise FormatError(f"{self.path}: stream {name} declared as {dtype} {shape}, "
                                  f"but the catalog says {spec.dtype.name} {spec.shape}")
            table[sid.encode()] = _Pending(spec)
        return table

    # -- body -------------------------------------------------------------------
    def load(self) -> Recording:
        """Read the whole file: runs of sample lines are decoded straight into the result's arrays."""
        self._collect = collect = Collector([p.spec for p in self._streams.values()], os.fstat(self._file.fileno()).st_size)
        try:
            for block in self.blocks():
                collect.add(block)
        finally:
            collect.close()
        return Recording(path=self.path, format=self.format, header=self.header, clock=self.clock, events=self.events,
                         footer=self.footer, streams=collect.streams(self.header.streams), problems=list(self.problems))

    def blocks(self) -> Iterator[FrameBlock]:
        if self._read:
            raise FormatError(f"{self.path}: blocks() can be iterated only once per reader")
        self._read = True
        self._lines = LineBuffer(self._file, _MAX_LINE)
        try:
            yield from self._body()
        finally:
            self._lines.close()
            self._file.close()

    def _body(self) -> Iterator[FrameBlock]:
        """The line loop: runs of sample lines in the writer's layout are decoded as one array,
        other sample lines of that layout take a short path, everything else the long one."""
        by_prefix = {k + b'"': p for k, p in self._streams.items() if len(k) == 1}
        src = self._lines
        assert src is not None, "the body is read only after the file is open"
        lineno = self._lineno
        in_body = True  # mirrors self._state is _BODY, which only _control changes
        crc32 = zlib.crc32
        crc, since = self._seal_crc, self._seal_lines  # the running checksum (locals: the hot loop)
        while True:
            if in_body and self._runs and src.startswith(b'<s k="'):
                run = self._run(src, by_prefix)
                if run is not None:
                    run_pend, nbytes, block = run
                    if run_pend.raw:  # keep the stream's samples in file order
                        yield from self._decode(run_pend)
                    crc = fast_crc32(src.view(nbytes), crc)  # whole writer lines: their bytes as checksummed
                    src.skip(nbytes)
                    since += len(block)
                    lineno += len(block)
                    yield block
                    continue
            line = src.readline()
            if not line:
                break
            lineno += 1
            if in_body and line.startswith(b'<s k="'):
                pend = by_prefix.get(line[6:8])  # single-digit stream id and its closing quote
                if pend is not None and (len(line) < _MAX_LINE or line.endswith(b"\n")):
                    crc = crc32(line if line.endswith(b">\n") else line.strip() + b"\n", crc)
                    since += 1
                    pend.raw.append(line)
                    pend.lines.append(lineno)
                    if len(pend.raw) >= BLOCK_SAMPLES:
                        yield from self._decode(pend)
                    continue
            content = line.strip()
            if content.startswith(b"<sum "):
                yield from self._seal(content, lineno, crc, since)
                crc, since = 0, 0
                continue
            if content:  # the checksum covers each line as written, whatever its indentation
                crc = crc32(content + b"\n", crc)
                since += 1
            yield from self._control(line, lineno)
            in_body = self._state is _BODY
        self._lineno = lineno
        for pend in sorted(self._streams.values(), key=lambda p: p.lines[0] if p.lines else 0):
            if pend.raw:
                yield from self._decode(pend)
        self._flush_skipped()
        self.problems.extend(text for _, text in sorted(self._skips))  # blocks are decoded out of line order
        if self._state is not _ENDED or self.footer is None:
            self._truncated(lineno)

    def _run(self, src: LineBuffer, by_prefix: dict[bytes, _Pending]) -> tuple[_Pending, int, FrameBlock] | None:
        """Decode the sample lines ahead that are all of one stream, of one length and in the
        writer's layout (None when fewer than two are: they take the line loop).

        A run stops before the first line that does not decode; that line goes through the
        line loop, which reports it if it is damaged. After runs that found no line, the
        next attempts wait for more and more lines (a file in another layout costs little).
        """
        if self._run_pause:
            self._run_pause -= 1
            return None
        first = src.peek(0, 8)
        pend = by_prefix.get(first[6:])
        length = src.line_length() if pend is not None and pend.runs else None
        if pend is None or length is None or length >= _MAX_LINE or src.peek(length, length + 8) != first:
            return None
        rows = src.run(length, first, BLOCK_SAMPLES)
        # in place only when no pending lines of the stream will go first
        out = self._collect.claim(pend.spec.name, len(rows)) if self._collect is not None and not pend.raw else None
        n, arrays = xml_block.decode_run(rows, pend.spec, out)
        if n < 2:
            self._run_fails = min(2 * self._run_fails + 1, BLOCK_SAMPLES)
            self._run_pause = self._run_fails
            return None
        self._run_fails = 0
        self._run_pause = int(n < len(rows))  # the line after the run did not decode: not again
        t, q, values, r = arrays
        return pend, n * length, FrameBlock(pend.spec.name, t, q, values.reshape(n, *pend.spec.shape), r)

    def _control(self, line: bytes, lineno: int) -> Iterator[FrameBlock]:
        """Every other line: footer, end, clock records, other layouts, damage."""
        state = self._state
        if len(line) == _MAX_LINE and not line.endswith(b"\n"):
            self._skip_long_line(lineno, line)
        elif state is _FOOTER:
            self._footer_lines.append(line)
            if b"</footer>" in line:
                self._footer(lineno)
        elif state is _ENDED:
            if line.strip():
                self._bad(lineno, "text after </recording>", line)
        elif line.strip() == b"</recording>":
            self._state = _ENDED
        elif state is _AFTER_FOOTER:
            if line.strip():
                self._bad(lineno, "text after the footer", line)
        elif line.lstrip().startswith(b"<footer"):
            self._state = _FOOTER
            self._footer_lines = [line]
            if b"</footer>" in line or line.rstrip().endswith(b"/>"):
                self._footer(lineno)
        else:
            yield from self._other(line, lineno)

    def _other(self, line: bytes, lineno: int) -> Iterator[FrameBlock]:
        """A line off the fast path: a sample in another layout, clock, comment, or damage."""
        stripped = line.strip()
        if not stripped or (stripped.startswith(b"<!--") and stripped.endswith(b"-->")):
            return
        if stripped.startswith(b"<clock"):
            try:
                self.clock.append(xml_meta.parse_clock(etree.fromstring(stripped)))
            except (etree.XMLSyntaxError, ValueError) as exc:
                self._bad(lineno, f"damaged clock record ({exc})", line)
            return
        if stripped.startswith(b"<event"):
            try:
                self.events.append(xml_meta.parse_event(etree.fromstring(stripped)))
            except (etree.XMLSyntaxError, ValueError) as exc:
                self._bad(lineno, f"damaged event record ({exc})", line)
            return
        parsed = xml_block.parse_sample_line(line)
        if parsed is None:
            if not (self._newer_minor and _is_element(stripped)):  # newer minor versions may add elements
                self._bad(lineno, "not a sample, clock record or footer", line)
            return
        pend = self._streams.get(parsed[0])
        if pend is None:
            self._bad(lineno, f"sample of unknown stream id {parsed[0][:20]!r}", line)
            return
        pend.raw.append(line)
        pend.lines.append(lineno)
        if len(pend.raw) >= BLOCK_SAMPLES:
            yield from self._decode(pend)

    def _skip_long_line(self, lineno: int, head: bytes) -> None:
        """Pass over a line too long to be ours without holding it in memory."""
        line = head
        assert self._lines is not None, "lines are read only after the file is open"
        while len(line) == _MAX_LINE and not line.endswith(b"\n"):
            line = self._lines.readline()
        if line.endswith(b"\n"):
            self._bad(lineno, f"line longer than {_MAX_LINE} bytes", head[:_SNIPPET] + b"\n")
        else:
            self._cut = True  # it runs to the end of the file

    def _footer(self, lineno: int) -> None:
        lines, self._footer_lines = self._footer_lines, []
        self._state = _AFTER_FOOTER
        try:
            self.footer = xml_meta.parse_footer(etree.fromstring(b"".join(lines).strip()))
        except (etree.XMLSyntaxError, ValueError) as exc:
            self._bad(lineno, f"damaged footer ({exc})", lines[-1])

    # -- checksums --------------------------------------------------------------
    def _seal(self, line: bytes, lineno: int, crc: int, since: int) -> Iterator[FrameBlock]:
        """Check the lines since the previous seal against this ``<sum>`` line.

        On a mismatch the samples waiting to be decoded are decoded first: a damaged
        line found there is the precise report (and explains the mismatch).
        """
        first = self._seal_from
        self._seal_from = lineno + 1
        seal = xml_meta.parse_sum(line)
        if seal is not None and seal == (since, crc):
            self.sealed_lines += since
            self._bad_count = 0
            return
        for pend in sorted(self._streams.values(), key=lambda p: p.lines[0] if p.lines else 0):
            if pend.raw:
                yield from self._decode(pend)
        explained, self._bad_count = self._bad_count > 0, 0
        if explained:
            return
        self.damaged_blocks.append((first, lineno))
        why = ("its checksum line is damaged" if seal is None else
               f"{since} lines where {seal[0]} were written" if seal[0] != since else
               "their bytes changed after they were written (CRC mismatch)")
        message = f"lines {first}-{lineno - 1} fail their checksum: {why}"
        if self.strict:
            raise CorruptRecordingError(message, path=self.path, position=first, where="line")
        self.problems.append(f"{self.path}: lines {first}-{lineno - 1}: fail their checksum ({why}); "
                             "the samples in them are kept but may be wrong")

    # -- block decoding ---------------------------------------------------------
    def _decode(self, pend: _Pending) -> Iterator[FrameBlock]:
        raw, lines = pend.take()
        spec = pend.spec
        t, q, values, ok, r = xml_block.decode_lines(spec, raw)
        if not ok.all():
            for i in np.flatnonzero(~ok).tolist():
                self._bad(lines[i], f"damaged {spec.name} sample", raw[i])
            t, q, values, r = t[ok], q[ok], values[ok], r[ok]
        if len(t):
            yield FrameBlock(spec.name, t, q, values.reshape(len(t), *spec.shape), r)

    # -- problems ---------------------------------------------------------------
    def _bad(self, lineno: int, reason: str, line: bytes) -> None:
        if line and not line.endswith(b"\n"):
            self._cut = True  # the cut last line of a truncated file: reported as truncation
            return
        self._bad_count += 1
        if self.strict:
            snippet = f": {line[:_SNIPPET]!r}" if line else ""
            raise CorruptRecordingError(f"{reason}{snippet}", path=self.path, position=lineno, where="line")
        prev = self._skipped
        if prev is not None and prev[2] == reason and lineno == prev[1] + 1:
            self._skipped = (prev[0], lineno, reason)
            return
        self._flush_skipped()
        self._skipped = (lineno, lineno, reason)

    def _flush_skipped(self) -> None:
        if self._skipped is None:
            return
        first, last, reason = self._skipped
        where = f"line {first}" if first == last else f"lines {first}-{last}"
        self._skips.append((first, f"{self.path}: {where}: skipped ({reason})"))
        self._skipped = None

    def _truncated(self, lineno: int) -> None:
        if self._state is _FOOTER:
            what = "inside the footer"
        elif self.footer is None:
            what = "without a footer"
        else:
            what = "before </recording>"
        detail = f"file ends {what}" + (f"; line {lineno} is cut off and was dropped" if self._cut else "")
        if self.strict:
            raise TruncatedRecordingError(f"truncated recording: {detail}", path=self.path,
                                          position=lineno, where="line")
        self.problems.append(f"{self.path}: line {lineno}: truncated recording: {detail}")


def _is_element(text: bytes) -> bool:
    try:
        etree.fromstring(text)
    except etree.XMLSyntaxError:
        return False
    return True


def _looks_like_start(line: bytes) -> bool:
    s = line.lstrip(b"\xef\xbb\xbf \t\r\n")
    return s.startswith(b"<?xml") or s.startswith(b"<recording") or not s
