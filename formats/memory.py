"""Large arrays for readers that fill them once."""

from __future__ import annotations

import numpy as np

try:
    from numpy._core.multiarray import _set_madvise_hugepage  # type: ignore[attr-defined]  # private: not in the stubs
except ImportError:  # numpy < 2
    try:
        from numpy.core.multiarray import _set_madvise_hugepage  # type: ignore[no-redef]  # the same function
    except ImportError:
        _set_madvise_hugepage = None


def empty_array(shape: tuple[int, ...], dtype) -> np.ndarray:
    """``np.empty`` without transparent huge pages.

    numpy asks the kernel for huge pages for big arrays; where the kernel has to
    compact memory to find them (THP ``defrag=madvise``), the first such array
    of a process costs more than all the page faults it saves
    (docs/results/bench_import.md).
    """
    if _set_madvise_hugepage is None:
        return np.empty(shape, dtype)
    previous = _set_madvise_hugepage(False)
    try:
        return np.empty(shape, dtype)
    finally:
        _set_madvise_hugepage(previous)
