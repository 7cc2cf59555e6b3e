"""Reading at priority: the thread that reads a device asks the scheduler to run it first.

Simulators ask the same for their streaming threads: they stand for hardware, whose timing
no host load disturbs.

A read delayed by the host's other work is a sample stamped late (its read
time) and a backlog to drain; the device clock's fit (docs/time.md) removes
the delay from ``t_ns``, and priority keeps the delays short in the first
place. Linux lets a thread lower its nice value below 0 only with
CAP_SYS_NICE or a ``RLIMIT_NICE`` allowance; without them the thread runs at
normal priority and the log says so.
"""

from __future__ import annotations

import ctypes
import logging
import os
import threading

log = logging.getLogger("handle.priority")

READ_NICE = -10  # the reading thread's nice value (normal threads: 0)


def raise_priority(what: str, nice: int = READ_NICE, *, quiet: bool = False) -> bool:
    """Give the calling thread nice value ``nice``; log (unless ``quiet``) and return False when not allowed."""
    try:
        os.setpriority(os.PRIO_PROCESS, threading.get_native_id(), nice)
    except (PermissionError, OSError) as exc:
        if quiet:
            return False
        log.warning("%s: could not raise the reading thread's priority to nice %d (%s); it reads at normal "
                    "priority (grant CAP_SYS_NICE or a nice limit, e.g. 'ulimit -e 30', to allow it)",
                    what, nice, exc.strerror or exc)
        return False
    log.info("%s: reading thread at nice %d", what, nice)
    return True


PR_SET_TIMERSLACK = 29  # linux/prctl.h
HARDWARE_SLACK_NS = 1  # a simulated device's timer: as exact as the kernel's timers go


def precise_timers(slack_ns: int = HARDWARE_SLACK_NS) -> bool:
    """Set the calling thread's timer slack (Linux ``PR_SET_TIMERSLACK``); False where not available.

    A normal thread's sleeps and timeouts end up to 50 µs late, by an amount that
    wanders as the kernel coalesces them with other timers. A simulator's thread
    stands for a device's crystal-driven timer, which sends each record when it is
    taken: it asks for the kernel's exact timers instead.
    """
    try:
        libc = ctypes.CDLL(None, use_errno=True)
        return libc.prctl(PR_SET_TIMERSLACK, int(slack_ns), 0, 0, 0) == 0
    except (OSError, AttributeError):
        return False
