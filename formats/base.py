"""Writer and reader contracts that both file formats implement.

A writer is a listener: feed it frames (live acquisition) or frame blocks
(bulk conversion); it keeps the footer statistics itself. A reader is
iterable: ``blocks()`` streams the samples out as :class:`FrameBlock` s so a
large file never has to fit in memory; ``load()`` gathers them.
"""

from __future__ import annotations

import errno
import os
import time
from abc import ABC, abstractmethod
from collections import defaultdict
from collections.abc import Iterator
from typing import Any

import numpy as np

from acq_common.errors import FormatError

from .frames import Frame, FrameBlock
from .meta import CLOSE_STATES, OUTAGE_KINDS, ClockRecord, Event, Footer, Header, StreamStats
from .recording import Recording, StreamData


def write_all(f, data: bytes) -> None:
    """Write every byte of ``data`` to the unbuffered file ``f``: a disk that fills during a
    write takes only part of it (a short count, no error); the rest is written or raises OSError."""
    view = memoryview(data)
    while view:
        n = f.write(view)
        if not n:
            raise OSError(errno.ENOSPC, os.strerror(errno.ENOSPC))
        view = view[n:]


class RecordingWriter(ABC):
    """Base of the XML and MCAP writers.

    Subclasses implement ``_write_block``, ``_write_clock``, ``_write_event`` and ``_finish``;
    the base tracks counts and time spans for the footer and guards against
    use after close. Use as a context manager: leaving it by an exception
    closes the file with ``closed="error"`` and the exception text.
    """

    suffix: str = ""

    def __init__(self, path: str | os.PathLike, header: Header) -> None:
        self.path = os.fspath(path)
        self.header = header
        self.footer = Footer()
        self._closed = False

    # -- public API ---------------------------------------------------------
    def write(self, frame: Frame) -> None:
        """Write one frame."""
        self.write_block(FrameBlock(frame.stream, np.array([frame.t_ns], dtype=np.int64), np.array([frame.seq], dtype=np.int64),
                                    frame.values[None, ...], np.array([frame.read_ns], dtype=np.int64)))

    def write_block(self, block: FrameBlock) -> None:
        """Write many frames of one stream at once."""
        self._check_open()
        if block.stream not in self.header.streams:
            raise FormatError(f"{self.path}: stream {block.stream} is not declared in the header")
        if len(block) == 0:
            return
        self._write_block(block)
        stats = self.footer.streams.setdefault(block.stream, StreamStats())
        stats.add(int(block.t_ns[0]), int(block.t_ns[-1]), len(block))

    def add_clock(self, record: ClockRecord) -> None:
        """Write a clock record (NTP status or coordinator offset estimate)."""
        self._check_open()
        self._write_clock(record)

    def close(self, *, dropped: int = 0, parse_errors: int = 0, closed: str = "clean", reason: str = "",
              closed_ns: int | None = None, rejected: dict[str, int] | None = None) -> Footer:
        """Write the footer and close the file. Idempotent.

        ``closed_ns`` is the close time to record (default: now); a converter
        passes the source file's, so a converted file says when it was recorded.
        """
        if self._closed:
            return self.footer
        if closed not in CLOSE_STATES:
            raise ValueError(f"closed must be one of {CLOSE_STATES}, not {closed!r}")
        self.footer.dropped = dropped
        self.footer.parse_errors = parse_errors
        self.footer.rejected = {k: int(v) for k, v in (rejected or {}).items() if v}
        self.footer.closed = closed
        self.footer.reason = reason
        self.footer.closed_ns = time.time_ns() if closed_ns is None else int(closed_ns)
        self._closed = True
        self._finish(self.footer)
        return self.footer

    def flush(self) -> None:
        """Push buffered samples to the OS (writers also flush on their own at least every second)."""

    def drop_buffered(self) -> None:
        """Forget samples not yet handed to the OS (after a failed write: the file then holds
        exactly what was written, so a footer counted from it is true)."""

    @property
    def closed(self) -> bool:
        return self._closed

    def __enter__(self) -> "RecordingWriter":
        return self

    def __exit__(self, exc_type, exc, tb) -> None:
        if exc is None:
            self.close()
        else:
            self.close(closed="error", reason=f"{exc_type.__name__}: {exc}")

    # -- for subclasses -----------------------------------------------------
    def _check_open(self) -> None:
        if self._closed:
            raise FormatError(f"{self.path}: writer is closed")

    def add_event(self, event: Event) -> None:
        """Write an event record (an outage, a note, a marker); counted in the footer."""
        self._check_open()
        self._write_event(event)
        self.footer.events += 1
        if event.kind in OUTAGE_KINDS:
            self.footer.outage_ns += event.duration_ns

    @abstractmethod
    def _write_block(self, block: FrameBlock) -> None: ...

    @abstractmethod
    def _write_clock(self, record: ClockRecord) -> None: ...

    @abstractmethod
    def _write_event(self, event: Event) -> None: ...

    @abstractmethod
    def _finish(self, footer: Footer) -> None: ...


class RecordingReader(ABC):
    """Base of the XML and MCAP readers.

    ``header`` is available after construction. ``clock``, ``events`` and
    ``footer`` are complete once ``blocks()`` has been exhausted (XML
    interleaves them with samples). With ``strict=False`` damaged parts are skipped and
    described in ``problems`` instead of raising.
    """

    format: str = ""

    def __init__(self, path: str | os.PathLike, *, strict: bool = True) -> None:
        self.path = os.fspath(path)
        self.strict = strict
        self.clock: list[ClockRecord] = []
        self.events: list[Event] = []
        self.footer: Footer | None = None
        self.problems: list[str] = []

    @property
    @abstractmethod
    def header(self) -> Header: ...

    @abstractmethod
    def blocks(self) -> Iterator[FrameBlock]:
        """Stream every sample out, in file order, as blocks of one stream each."""

    def frames(self) -> Iterator[Frame]:
        for block in self.blocks():
            yield from block.frames()

    def load(self) -> Recording:
        """Read the whole file into a :class:`Recording`."""
        parts: dict[str, list[FrameBlock]] = defaultdict(list)
        for block in self.blocks():
            parts[block.stream].append(block)
        names = list(self.header.streams) + [n for n in parts if n not in self.header.streams]
        streams = {n: StreamData.concat(n, parts.get(n, [])) for n in names}
        return Recording(
            path=self.path,
            format=self.format,
            header=self.header,
            clock=self.clock,
            events=self.events,
            footer=self.footer,
            streams=streams,
            problems=list(self.problems),
        )

    def close(self) -> None:
        """Release the file (readers also close when exhausted)."""

    def __enter__(self) -> "RecordingReader":
        return self

    def __exit__(self, *exc: Any) -> None:
        self.close()
