"""The body of an XML recording, read in large blocks: one line at a time, or a run of lines at once.

:class:`LineBuffer` reads the file into one reused buffer (no new memory per block, so
no page faults after the first) and hands out either the next line, exactly as
``file.readline(max_line)`` would, or a 2-D view of the lines that follow when they
all have the same length: the reader decodes such a run of sample lines with numpy
as one array and checksums its bytes in one call.
"""

from __future__ import annotations

import io
import mmap
from concurrent.futures import Future, ThreadPoolExecutor

import numpy as np

_NEWLINE = 10
_FIRST_STEP = 64  # lines checked at first for a run


class LineBuffer:
    """Lines of ``file`` from its current position; a line is at most ``max_line`` bytes.

    Two buffers take turns: while the lines of one are handed out, a background thread
    reads the next block of the file into the other (reading releases the GIL). Call
    :meth:`close` before closing the file.
    """

    def __init__(self, file: io.BufferedIOBase, max_line: int, block: int = 16 << 20) -> None:
        self._file = file
        self._max = max_line
        # each buffer: room for the rest of the previous one (less than a line), then a block;
        # anonymous maps, so only the pages a small file fills are ever touched
        self._spare = mmap.mmap(-1, max_line + block)
        self._buf = mmap.mmap(-1, max_line + block)
        self._spare_arr = np.frombuffer(self._spare, dtype=np.uint8)
        self._arr = np.frombuffer(self._buf, dtype=np.uint8)
        self._pos = self._end = 0
        self._eof = False
        self._reader = ThreadPoolExecutor(max_workers=1, thread_name_prefix="xml-read")
        self._next: Future | None = None

    def close(self) -> None:
        """Wait for a read under way and stop the background thread (the buffers go with the object)."""
        self._reader.shutdown(wait=True, cancel_futures=True)

    def _read_block(self, buf: mmap.mmap) -> int:
        """Read into ``buf`` after its first ``max_line`` bytes until it is full or the file ends."""
        view = memoryview(buf)
        end = self._max
        while end < len(buf):
            n = self._file.readinto(view[end:])
            if not n:
                break
            end += n
        return end - self._max

    def _fill(self) -> None:
        """Go on in the other buffer: what is left of this one, then the block read meanwhile."""
        n = self._next.result() if self._next is not None else self._read_block(self._spare)
        self._next = None
        left = self._end - self._pos
        start = self._max - left
        self._spare[start : self._max] = self._buf[self._pos : self._end]
        self._buf, self._spare = self._spare, self._buf
        self._arr, self._spare_arr = self._spare_arr, self._arr
        self._pos, self._end = start, self._max + n
        if n < len(self._buf) - self._max:
            self._eof = True
        else:
            self._next = self._reader.submit(self._read_block, self._spare)

    def _ensure(self, n: int) -> None:
        if self._end - self._pos < n and not self._eof:
            self._fill()

    def _newline(self) -> int:
        """Index of the next newline within ``max_line`` bytes, reading on if needed (-1: none)."""
        i = self._buf.find(b"\n", self._pos, min(self._end, self._pos + self._max))
        if i < 0 and self._end - self._pos < self._max and not self._eof:
            self._fill()
            i = self._buf.find(b"\n", self._pos, min(self._end, self._pos + self._max))
        return i

    def readline(self) -> bytes:
        """The next line with its newline (b"" at the end; at most ``max_line`` bytes, like ``readline``)."""
        i = self._newline()
        stop = i + 1 if i >= 0 else min(self._end, self._pos + self._max)
        line = bytes(self._buf[self._pos : stop])
        self._pos = stop
        return line

    def startswith(self, prefix: bytes) -> bool:
        """Do the next bytes start with ``prefix``?"""
        self._ensure(len(prefix))
        return self._buf[self._pos : min(self._end, self._pos + len(prefix))] == prefix

    def peek(self, start: int, stop: int) -> bytes:
        """Bytes ``start:stop`` ahead of the position (what the buffer holds of them)."""
        return bytes(self._buf[self._pos + start : min(self._end, self._pos + stop)])

    def line_length(self) -> int | None:
        """Length of the next line with its newline, None if it has none within ``max_line`` bytes."""
        i = self._newline()
        return None if i < 0 else i + 1 - self._pos

    def run(self, length: int, first: bytes, limit: int) -> np.ndarray:
        """The next lines of ``length`` bytes that start with ``first``, as an (n, length) view
        (at most ``limit``, only of what is in the buffer; valid until the next read).

        Checked in growing steps, so a short run costs little. A run is not read on for: one
        cut by the end of the buffer goes on with the next call."""
        avail = min(limit, (self._end - self._pos) // length)
        rows = self._arr[self._pos : self._pos + avail * length].reshape(avail, length)
        head = np.frombuffer(first, dtype="<u8")[0] if len(first) == 8 else None
        n, step = 0, _FIRST_STEP
        while n < avail:
            part = rows[n : n + step]
            like = part[:, length - 1] == _NEWLINE
            if head is not None and length >= 8:  # the first 8 bytes as one number
                like &= part[:, :8].view("<u8")[:, 0] == head
            else:
                for k, byte in enumerate(first):
                    like &= part[:, k] == byte
            if not like.all():
                return rows[: n + int(np.argmin(like))]
            n += len(part)
            step *= 4
        return rows

    def view(self, nbytes: int) -> memoryview:
        """The next ``nbytes`` bytes (valid until the next read)."""
        return memoryview(self._buf)[self._pos : self._pos + nbytes]

    def skip(self, nbytes: int) -> None:
        """Move past ``nbytes`` bytes that are in the buffer."""
        self._pos += nbytes
