"""A client caps glibc's malloc arenas (acq_clients/malloc_arenas.py): measured in a process
whose threads allocate at once, by the heaps glibc itself reports (``malloc_info``)."""

from __future__ import annotations

import os
import subprocess
import sys

import pytest

from replay.lab import repo_pythonpath

pytestmark = pytest.mark.skipif(not sys.platform.startswith("linux"), reason="glibc's allocator")

# Eight threads allocate together (held at a barrier), then the process counts glibc's heaps.
PROBE = """
import ctypes, sys, tempfile, threading
from acq_clients.malloc_arenas import limit_malloc_arenas
applied = limit_malloc_arenas() if sys.argv[1] == "limit" else None
together = threading.Barrier(8)
def allocate():
    together.wait()
    held = [bytes(2000) for _ in range(1000)]
    together.wait()
threads = [threading.Thread(target=allocate) for _ in range(8)]
for t in threads: t.start()
for t in threads: t.join()
libc = ctypes.CDLL(None)
libc.fopen.restype = ctypes.c_void_p
libc.fopen.argtypes = [ctypes.c_char_p, ctypes.c_char_p]
libc.malloc_info.argtypes = [ctypes.c_int, ctypes.c_void_p]
libc.fclose.argtypes = [ctypes.c_void_p]
with tempfile.NamedTemporaryFile(suffix=".xml") as out:
    fp = libc.fopen(out.name.encode(), b"w")
    libc.malloc_info(0, fp)
    libc.fclose(fp)
    print(applied, open(out.name).read().count("<heap nr="))
"""


def _heaps(mode: str, **env: str) -> tuple[str, int]:
    run_env = {k: v for k, v in os.environ.items() if k != "MALLOC_ARENA_MAX"}
    run_env.update(PYTHONPATH=repo_pythonpath(), **env)
    out = subprocess.run([sys.executable, "-c", PROBE, mode], capture_output=True, text=True, env=run_env,
                         timeout=60, check=True).stdout.split()
    return out[0], int(out[1])


def test_the_limit_keeps_threads_that_allocate_together_to_two_arenas():
    applied, heaps = _heaps("limit")
    assert applied == "True"
    assert heaps <= 2
    _, unlimited = _heaps("none")
    assert unlimited > 2, "glibc made no arena per thread here: the probe shows nothing"


def test_an_operators_malloc_arena_max_stands():
    applied, heaps = _heaps("limit", MALLOC_ARENA_MAX="4")
    assert applied == "False"
    assert 2 < heaps <= 4
