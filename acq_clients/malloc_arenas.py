"""A client process's malloc arenas: a few shared ones, not one for each of its threads.

glibc's allocator gives each thread that allocates while the others do an arena of its own,
up to eight a core. A client has about a dozen threads (reading, writing, status, Zenoh's
runtime), and every arena keeps the free pieces of what was allocated in it: over hours of
runs a client's anonymous memory grows by those pieces while the bytes in use do not
(docs/results/bench_soak.md). Two arenas hold the same work in less memory; the threads
that allocate most (the reading thread and Zenoh's) still get one each in turn, and an
arena's lock costs nothing beside the interpreter's own.
"""

from __future__ import annotations

import ctypes
import os
import sys

M_ARENA_MAX = -8  # <malloc.h>
CLIENT_ARENAS = 2


def limit_malloc_arenas(n: int = CLIENT_ARENAS) -> bool:
    """Let glibc make at most ``n`` arenas from now on (call it before the threads start).

    False where it does not apply: not Linux, an allocator without ``mallopt`` or that
    refuses it (musl), or ``MALLOC_ARENA_MAX`` set in the environment (the operator's
    choice stands)."""
    if not sys.platform.startswith("linux") or os.environ.get("MALLOC_ARENA_MAX"):
        return False
    try:
        mallopt = ctypes.CDLL(None).mallopt
    except (OSError, AttributeError):
        return False
    mallopt.argtypes = [ctypes.c_int, ctypes.c_int]
    return bool(mallopt(M_ARENA_MAX, n))
