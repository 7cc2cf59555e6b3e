"""Process-tree helpers for tests that start a program with children of its own."""

from __future__ import annotations

import subprocess

import psutil


def still_running(children: list[psutil.Process], timeout: float) -> list[str]:
    """Those of ``children`` alive after ``timeout`` seconds, by their command (for a message)."""
    _, alive = psutil.wait_procs(children, timeout=timeout)
    return [" ".join(p.cmdline()[2:5]) for p in alive]


def end_all(proc: subprocess.Popen, children: list[psutil.Process]) -> None:
    """Kill ``proc`` and ``children`` where still running: whatever a test's outcome, nothing stays."""
    if proc.poll() is None:
        proc.kill()
    proc.wait()
    for p in children:
        try:
            p.kill()
        except psutil.NoSuchProcess:
            pass
