"""The XML recording writer: one element per line, batches sealed by a ``<sum>`` line.

Every batch of lines the writer hands to the OS is sealed by a ``<sum>`` line: the
number of lines since the previous seal and the CRC-32 of their bytes (format 1.1;
docs/format-xml.md).
"""

from __future__ import annotations

import os
import threading
import time
import weakref

from acq_common.errors import FormatError
from formats.base import RecordingWriter, write_all
from formats.frames import FrameBlock
from formats.meta import ClockRecord, Event, Footer, Header

from . import codec as xml_codec
from . import meta as xml_meta

_BUFFER_BYTES = 1 << 20


class XmlWriter(RecordingWriter):
    """Write a recording as XML, incrementally.

    Samples are buffered in memory and handed to the OS when the buffer
    reaches 1 MiB and whenever its oldest part is ``flush_interval_s / 2``
    old, checked on every write and by a background thread every quarter
    interval (so also when samples stop coming). Nothing is held longer than
    ``flush_interval_s``: a writer killed even by SIGKILL leaves every older
    sample in the file. :meth:`flush` pushes everything out at once. With
    ``fsync`` every flush also asks the OS to write the data to the disk
    (power-loss safety, at the cost of disk syncs). ``background_flush=False``:
    no thread of its own; the owner calls :meth:`flush_if_due` often enough.
    """

    suffix = ".xml"

    def __init__(self, path: str | os.PathLike, header: Header, *, flush_interval_s: float = 1.0,
                 fsync: bool = False, background_flush: bool = True) -> None:
        super().__init__(path, header)
        if flush_interval_s <= 0:
            raise ValueError("flush_interval_s must be positive")
        self.flush_interval_s = float(flush_interval_s)
        self._fsync = fsync
        self._ids = {name: f'<s k="{i}" t="'.encode() for i, name in enumerate(header.streams)}
        self._chunks: list[bytes] = []
        self._size = 0
        self._oldest = 0.0
        self._lock = threading.Lock()  # flush() may come from a client's tick thread
        try:
            self._file = open(self.path, "wb", buffering=0)
        except OSError as exc:
            raise FormatError(f"{self.path}: cannot create: {exc.strerror}") from exc
        self._error: FormatError | None = None
        try:
            self._put((xml_meta.root_open(header.format_version) + xml_meta.header_text(header)).encode("utf-8"))
            self.flush()
        except BaseException:
            self._file.close()
            raise
        self._stop = threading.Event()
        self._flusher = None
        if background_flush:
            self._flusher = threading.Thread(target=_flush_loop, args=(weakref.ref(self), self._stop),
                                             name="xml-writer-flush", daemon=True)
            self._flusher.start()

    def _write_block(self, block: FrameBlock) -> None:
        head = self._ids[block.stream]
        payloads = xml_codec.encode_payloads(block.values)
        lines = [
            b"%s%d\" q=\"%d\" r=\"%d\">%s</s>\n" % (head, t, q, r, p)
            for t, q, r, p in zip(block.t_ns.tolist(), block.seq.tolist(), block.read_ns.tolist(), payloads)
        ]
        self._put(b"".join(lines))

    def _write_clock(self, record: ClockRecord) -> None:
        self._put(xml_meta.clock_text(record).encode("utf-8"))

    def _write_event(self, event: Event) -> None:
        self._put(xml_meta.event_text(event).encode("utf-8"))
        self.flush()  # an outage or a note is on disk at once, not a second later

    def _finish(self, footer: Footer) -> None:
        self._stop.set()
        if self._flusher is not None:
            self._flusher.join()
        try:
            self._put(xml_meta.footer_text(footer).encode("utf-8"), check=False)
            self._drain()
            self._file.write(xml_meta.ROOT_CLOSE)
        except OSError as exc:
            raise FormatError(f"{self.path}: cannot write the footer: {exc.strerror}") from exc
        finally:
            self._file.close()

    def _put(self, data: bytes, *, check: bool = True) -> None:
        if self._error is not None:
            raise self._error
        with self._lock:
            if not self._chunks:
                self._oldest = time.monotonic()
            self._chunks.append(data)
            self._size += len(data)
        if check and (self._size >= _BUFFER_BYTES or self._due()):
            self.flush()

    def drop_buffered(self) -> None:
        with self._lock:
            self._chunks.clear()
            self._size = 0

    def _due(self) -> bool:
        return bool(self._chunks) and time.monotonic() - self._oldest >= self.flush_interval_s / 2

    def flush_if_due(self) -> None:
        """Flush if the oldest buffered data has waited half the flush interval (the background check)."""
        if self._due() and not self._file.closed:
            self.flush()

    def flush(self) -> None:
        """Hand every buffered byte to the OS now."""
        if self._file.closed:
            return
        try:
            self._drain()
        except OSError as exc:
            raise FormatError(f"{self.path}: write failed: {exc.strerror}") from exc

    def _drain(self) -> None:
        with self._lock:
            if not self._chunks:
                return
            data = b"".join(self._chunks)
            self._chunks.clear()
            self._size = 0
            start = self._file.tell()
            try:
                write_all(self._file, data + xml_meta.seal(data))
                if self._fsync:
                    os.fsync(self._file.fileno())
            except OSError:
                # A full disk (or file-size limit) stops a write part way: roll back to the last
                # whole line, so the file never holds a cut line and the footer may fit in the space.
                self._roll_back(start)
                raise

    def _roll_back(self, offset: int) -> None:
        try:
            os.ftruncate(self._file.fileno(), offset)
            self._file.seek(offset)
        except OSError:
            pass  # not a regular file (e.g. /dev/full): nothing to roll back; the write error is what counts


def _flush_loop(ref: "weakref.ref[XmlWriter]", stop: threading.Event) -> None:
    """Background flushing; holds the writer only weakly so a forgotten writer can be collected."""
    writer = ref()
    if writer is None:
        return
    period = writer.flush_interval_s / 4
    del writer
    while not stop.wait(period):
        writer = ref()
        if writer is None:
            return
        try:
            writer.flush_if_due()
        except FormatError as exc:
            writer._error = exc  # raised by the next write from the owner's thread
            return
        del writer
