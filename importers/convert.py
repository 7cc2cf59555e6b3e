"""Convert a recording, block by block: XML <-> MCAP, or to CSV / Parquet tables.

Nothing is loaded whole: the reader's ``blocks()`` feed the writer directly.
Output goes to ``OUT.part`` first and is renamed when complete, so a failed
conversion never leaves a file that looks finished.
"""

from __future__ import annotations

import os
import shutil
import sys
from collections.abc import Iterator
from contextlib import contextmanager
from dataclasses import dataclass, field

import formats
from acq_common.errors import FormatError
from formats.camera.frames import not_samples
from formats.export import TABLE_FORMATS, TableExporter, csv_meta_path, open_exporter
from formats.frames import FrameBlock
from formats.meta import Footer

PROGRESS_MIN_BYTES = 16 << 20  # files smaller than this convert too fast for a bar to help
# A recorder flushes by time so a crash loses little; a conversion flushes by size only
# (its output is renamed into place when complete), so the bytes written do not depend on
# how fast the machine was: a parallel or loaded conversion equals the serial one.
CONVERT_FLUSH_S = 1e6
CUT_REASON = "source recording ended without a footer (cut short); converted what was intact"


@dataclass
class ConvertResult:
    """What a conversion wrote: samples per stream, and what the reader had to skip."""

    output: str
    format: str
    counts: dict[str, int] = field(default_factory=dict)
    problems: list[str] = field(default_factory=list)
    footer: Footer | None = None

    @property
    def samples(self) -> int:
        return sum(self.counts.values())


@contextmanager
def progress_bar(reader, enabled: bool | None):
    """A tqdm bar on stderr for ``reader``, or ``None``. ``enabled=None``: only for long
    files on a terminal. Counts bytes when the reader can tell its position, else samples."""
    path = reader.path
    size = os.path.getsize(path) if os.path.exists(path) else 0
    if enabled is None:
        enabled = size >= PROGRESS_MIN_BYTES and sys.stderr.isatty()
    if not enabled:
        yield None
        return
    from tqdm import tqdm

    by_bytes = callable(getattr(reader, "tell", None))
    footer = reader.footer  # some readers know the counts before the samples (MCAP summary)
    samples = sum(s.count for s in footer.streams.values()) if footer is not None else None
    with tqdm(total=size if by_bytes else samples, unit="B" if by_bytes else "sample", unit_scale=True,
              file=sys.stderr, desc=os.path.basename(path), leave=False) as bar:
        yield bar


def tracked_blocks(reader, bar) -> Iterator[FrameBlock]:
    """The reader's blocks, advancing ``bar`` by bytes read when the reader can tell, else by samples."""
    tell = getattr(reader, "tell", None)
    last = 0
    for block in reader.blocks():
        if bar is not None:
            if callable(tell):
                pos = int(tell())
                bar.update(max(0, pos - last))
                last = max(last, pos)
            else:
                bar.update(len(block))
        yield block


def _prepare_output(output: str, fmt: str, force: bool) -> str:
    folder = os.path.dirname(os.path.abspath(output))
    if not os.path.isdir(folder):
        raise FormatError(f"{output}: the folder {folder} does not exist")
    if os.path.isdir(output):
        raise FormatError(f"{output}: is a folder; give a file name for the {fmt} output")
    if os.path.exists(output) and not force:
        raise FormatError(f"{output}: already exists (use --force to replace it)")
    part = output + ".part"
    _remove_output(part, fmt)
    return part


def _remove_output(path: str, fmt: str) -> None:
    _remove(path)
    if fmt == "csv":
        _remove(csv_meta_path(path))


def _remove(path: str) -> None:
    if os.path.isdir(path):
        shutil.rmtree(path)
    elif os.path.exists(path):
        os.remove(path)


def _finish_output(part: str, output: str, fmt: str) -> None:
    _remove_output(output, fmt)
    if fmt == "csv":
        os.replace(csv_meta_path(part), csv_meta_path(output))
    os.replace(part, output)


def convert(src: str | os.PathLike, output: str | os.PathLike, fmt: str, *, strict: bool = True,
            force: bool = False, progress: bool | None = None) -> ConvertResult:
    """Convert ``src`` (XML or MCAP, by content) to ``output`` in ``fmt``
    (``xml``, ``mcap``, ``csv`` or ``parquet``: one table file, see ``formats.export``).

    Header, clock records and footer are carried over; a source cut before its
    footer (non-strict) gets ``closed="aborted"`` and a reason saying so.
    """
    src, output = os.fspath(src), os.fspath(output)
    if fmt not in formats.FORMATS and fmt not in TABLE_FORMATS:
        raise FormatError(f"unknown output format {fmt!r}")
    if os.path.abspath(src) == os.path.abspath(output):
        raise FormatError(f"{output}: input and output are the same file")
    with formats.open_reader(src, strict=strict) as reader:
        if getattr(reader.header, "kind", "") == "frames":
            raise not_samples(os.fspath(src), "handle convert")
        part = _prepare_output(output, fmt, force)
        try:
            result = _pump(reader, part, fmt, progress)
        except FormatError as exc:
            _remove_output(part, fmt)
            if part in str(exc) and type(exc) is FormatError:  # name the output given, not its temporary name
                raise FormatError(str(exc).replace(part, output)) from exc
            raise
        except BaseException:
            _remove_output(part, fmt)
            raise
    _finish_output(part, output, fmt)
    result.output = output
    return result


def _pump(reader, part: str, fmt: str, progress: bool | None) -> ConvertResult:
    header = reader.header
    table = fmt in TABLE_FORMATS
    sink = open_exporter(part, header, fmt) if table else formats.open_writer(part, header, fmt=fmt,
                                                                               flush_interval_s=CONVERT_FLUSH_S)
    result = ConvertResult(part, fmt)
    copied = (0, 0)  # clock records and events carried over so far
    try:
        with progress_bar(reader, progress) as bar:
            for block in tracked_blocks(reader, bar):
                copied = _copy_records(reader, sink, copied)
                sink.write_block(block)
                result.counts[block.stream] = result.counts.get(block.stream, 0) + len(block)
        _copy_records(reader, sink, copied)
    except BaseException as exc:
        if not isinstance(sink, TableExporter):
            sink.close(closed="error", reason=f"conversion failed: {exc}")
        raise
    result.problems = list(reader.problems)
    result.footer = reader.footer
    if table:
        sink.close(reader.footer, result.problems, source=reader.path)
    else:
        _close_writer(sink, reader.footer, result.problems)
    return result


def _copy_records(reader, sink, done: tuple[int, int]) -> tuple[int, int]:
    """Carry the clock records and events the reader has met since ``done`` over to the sink."""
    for record in reader.clock[done[0]:]:
        sink.add_clock(record)
    for event in reader.events[done[1]:]:
        sink.add_event(event)
    return len(reader.clock), len(reader.events)


def _close_writer(writer, footer: Footer | None, problems: list[str]) -> None:
    if footer is None:
        writer.close(closed="aborted", reason=_with_problems(CUT_REASON, problems))
        return
    reason = _with_problems(footer.reason, problems) if problems else footer.reason
    writer.close(dropped=footer.dropped, parse_errors=footer.parse_errors, rejected=footer.rejected, closed=footer.closed,
                 reason=reason,
                 closed_ns=footer.closed_ns)


def _with_problems(reason: str, problems: list[str]) -> str:
    if not problems:
        return reason
    note = f"{len(problems)} damaged part(s) of the source skipped on conversion"
    return f"{reason}; {note}" if reason else note
