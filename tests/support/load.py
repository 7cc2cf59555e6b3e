"""Busy processes that load the machine while timing tests run (docs/testing.md, "Under load").

A lab computer is rarely idle: timing claims are judged with ``n`` processes
spinning alongside (one per core loads a machine fully). They are started and
killed by the test run, by PID, also when a test fails.
"""

from __future__ import annotations

import subprocess
import sys
from contextlib import contextmanager
from typing import Iterator

SPIN = "while True: pass"


@contextmanager
def busy_processes(n: int) -> Iterator[list[subprocess.Popen]]:
    """``n`` processes each keeping one core busy, for the duration of the block."""
    procs: list[subprocess.Popen] = []
    try:
        for _ in range(n):
            procs.append(subprocess.Popen([sys.executable, "-c", SPIN], stdin=subprocess.DEVNULL,
                                          stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL))
        yield procs
    finally:
        for p in procs:
            p.kill()
        for p in procs:
            p.wait()
