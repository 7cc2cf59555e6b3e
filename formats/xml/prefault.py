"""Fresh output memory mapped in ahead of the decoding, by a background thread.

The first write to each page of a new array costs a page fault in which the kernel
finds and zeroes the page: for the 90 MB of a large Tekscan recording's values that is
about 35 ms more than the same writes into mapped memory. :class:`Prefault` takes those
faults in its own thread, a few megabytes ahead of where the importing thread writes
next, so the two overlap on a machine with a second core.

The thread writes one zero byte per page, only into pages that lie wholly after
everything the importing thread has claimed; a claim that reaches into the chunk being
touched waits for that chunk (a few hundred pages). So the two never write the same
bytes, and nothing the importer wrote is overwritten.
"""

from __future__ import annotations

import mmap
import threading

import numpy as np

_PAGE = mmap.PAGESIZE
# pages per touch: numpy releases the GIL only for larger assignments, so next to a thread
# running Python smaller chunks touch far slower (docs/results/bench_import.md)
_CHUNK = 512 * _PAGE
_AHEAD = 8 << 20  # bytes mapped in ahead of the last claim, per array


class _Area:
    __slots__ = ("flat", "skew", "front", "claimed")

    def __init__(self, array: np.ndarray) -> None:
        self.flat = array.reshape(-1).view(np.uint8)
        self.skew = self.flat.__array_interface__["data"][0] % _PAGE  # where in its page the array starts
        self.front = 0  # bytes before this are touched, or claimed before they were
        self.claimed = 0  # end of the importing thread's claims (bytes)


class Prefault:
    """Map in the pages of arrays just ahead of where they are being filled from the start."""

    def __init__(self) -> None:
        self._cond = threading.Condition()
        self._areas: dict[int, _Area] = {}
        self._busy: tuple[_Area, int] | None = None  # the area and the start of the chunk being touched
        self._stop = False
        self._idle = False  # the thread waits for claims
        self._thread: threading.Thread | None = None

    def claim(self, *claims: tuple[np.ndarray, int]) -> None:
        """The importing thread is about to write the first ``end`` bytes of each ``(array, end)``
        (C-contiguous arrays, each filled from its start): wait if the chunk being touched
        reaches into them, then let the thread go on ahead of them."""
        areas = self._areas
        if all((a := areas.get(id(array))) is not None and end + _AHEAD // 2 <= a.front for array, end in claims):
            return  # well inside what is mapped in already (the thread only ever touches past its front)
        with self._cond:
            wake = False
            for array, end in claims:
                area = self._areas.get(id(array))
                if area is None:
                    area = self._areas[id(array)] = _Area(array)
                while self._busy is not None and self._busy[0] is area and self._busy[1] < end:
                    self._cond.wait()
                area.claimed = max(area.claimed, end)
                wake |= area.front < min(len(area.flat), end + _AHEAD // 2)  # half the window left
            if self._thread is None:
                self._thread = threading.Thread(target=self._run, name="xml-prefault", daemon=True)
                self._thread.start()
            if wake and self._idle:
                self._cond.notify_all()

    def close(self) -> None:
        """Stop the thread (a chunk under way is finished first)."""
        with self._cond:
            self._stop = True
            self._cond.notify_all()
        if self._thread is not None:
            self._thread.join()
        self._areas.clear()  # no references to the arrays from here on

    def _next(self) -> tuple[_Area, int, int] | None:
        """The next chunk to touch (under the lock), or None when every area is far enough ahead."""
        for area in self._areas.values():
            # the first whole page after the claims
            first_free = -(-(area.skew + area.claimed) // _PAGE) * _PAGE - area.skew
            start = max(area.front, first_free)
            stop = min(len(area.flat), area.claimed + _AHEAD, start + _CHUNK)
            if stop - start >= _PAGE:
                return area, start, stop
        return None

    def _run(self) -> None:
        while True:
            with self._cond:
                job = self._next()
                while job is None and not self._stop:
                    self._idle = True
                    self._cond.wait()
                    self._idle = False
                    job = self._next()
                if self._stop:
                    return
                assert job is not None  # the wait ends with a job or at the stop
                area, start, stop = job
                self._busy = (area, start)
            area.flat[start:stop:_PAGE] = 0  # the kernel maps and zeroes each page (GIL released)
            with self._cond:
                area.front = stop
                self._busy = None
                self._cond.notify_all()
