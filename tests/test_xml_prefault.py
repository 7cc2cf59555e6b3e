"""The background mapping-in of output memory (formats/xml/prefault.py) never touches bytes
the importing thread has written or is about to write."""

from __future__ import annotations

import numpy as np

from formats.memory import empty_array
from formats.xml.prefault import Prefault


def test_claimed_writes_survive_the_touching():
    rng = np.random.default_rng(7)
    a = empty_array((48 << 20,), np.uint8)
    b = empty_array((3 << 20, 3), np.uint8)  # a second area, rows of 3 bytes (not page multiples)
    want_a = rng.integers(1, 256, a.shape, dtype=np.uint8)
    want_b = rng.integers(1, 256, b.shape, dtype=np.uint8)
    pre = Prefault()
    try:
        i = j = 0
        while i < len(a) or j < len(b):
            n = int(rng.integers(1, 1 << 18))
            pre.claim((a, min(len(a), i + n)))
            a[i : i + n] = want_a[i : i + n]
            i = min(len(a), i + n)
            m = int(rng.integers(1, 1 << 15))
            pre.claim((b, min(len(b), j + m) * 3))
            b[j : j + m] = want_b[j : j + m]
            j = min(len(b), j + m)
    finally:
        pre.close()
    assert np.array_equal(a, want_a)
    assert np.array_equal(b, want_b)


def test_the_thread_maps_pages_ahead_and_stops():
    import resource
    import threading

    a = empty_array((64 << 20,), np.uint8)
    pre = Prefault()
    try:
        pre.claim((a, 1))
        with pre._cond:  # the thread's progress, under its lock
            assert pre._cond.wait_for(lambda: pre._areas[id(a)].front >= 4 << 20, timeout=60)
            assert pre._areas[id(a)].front <= 9 << 20  # only a window ahead, not the whole array
        before = resource.getrusage(resource.RUSAGE_THREAD).ru_minflt
        a[1 : 4 << 20] = 1  # mapped in already: few faults in this thread
        faults = resource.getrusage(resource.RUSAGE_THREAD).ru_minflt - before
    finally:
        pre.close()
    assert faults < (4 << 20) // 4096 // 4
    assert not any(t.name == "xml-prefault" for t in threading.enumerate())
