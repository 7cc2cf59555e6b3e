"""Reading at priority: the thread that reads a device asks the scheduler to run it first.

Simulators ask for more for their streaming threads (:data:`HARDWARE_NICE`): they stand for
hardware, whose timing no host load disturbs.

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
from collections.abc import Iterator
from contextlib import contextmanager

log = logging.getLogger("handle.priority")

READ_NICE = -10  # the reading thread's nice value (normal threads: 0)
# A simulator's streaming thread plays hardware, whose timing no host load disturbs: one step
# above the clients that read it, so that a machine their reading threads fill still sends on
# time.
HARDWARE_NICE = -15


def raise_hardware_priority(what: str) -> bool:
    """A simulator's thread at :data:`HARDWARE_NICE`, else at the reading priority; False if neither."""
    return raise_priority(what, HARDWARE_NICE, quiet=True) or raise_priority(what, quiet=True)


# The real-time class's lowest priority: for a process that only plays hardware (a benchmark's
# simulated gloves, apart from their clients). Any normal thread, however nice, waits for
# other work on a machine that hundreds of clients fill (docs/results/bench_coordinator.md).
# The thread sleeps until each record is due, and the kernel keeps a share of every second
# for normal threads (sched_rt_runtime_us).
HARDWARE_RT_PRIORITY = 1


def raise_realtime_priority(what: str) -> bool:
    """Put the calling thread in the real-time class (``SCHED_FIFO``, :data:`HARDWARE_RT_PRIORITY`);
    False where that is not allowed (CAP_SYS_NICE or an ``RLIMIT_RTPRIO`` allowance) or not Linux."""
    try:
        os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(HARDWARE_RT_PRIORITY))
    except (AttributeError, PermissionError, OSError):
        return False
    log.info("%s: at real-time priority %d", what, HARDWARE_RT_PRIORITY)
    return True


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


def raise_process_priority(what: str, nice: int = READ_NICE) -> bool:
    """Give every thread of this process nice value ``nice`` (the threads it starts later inherit it
    from their creators); log and return False when not allowed.

    The coordinator asks for it: its time service and its run commands are on the critical path
    of every client's scheduled start, and a busy machine (its clients on it too, as in the
    benchmarks, or the operator's own programs) must not hold its replies back."""
    tids = [threading.get_native_id()]
    try:
        tids = sorted({*tids, *(int(t) for t in os.listdir("/proc/self/task"))})
    except OSError:
        pass  # not Linux: the calling thread, and the threads it starts from now on
    try:
        for tid in tids:
            os.setpriority(os.PRIO_PROCESS, tid, nice)
    except (PermissionError, OSError) as exc:
        log.warning("%s: could not raise its priority to nice %d (%s); it runs at normal priority (grant "
                    "CAP_SYS_NICE or a nice limit, e.g. 'ulimit -e 30', to allow it)", what, nice, exc.strerror or exc)
        return False
    log.info("%s: running at nice %d", what, nice)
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


@contextmanager
def starting_at_priority(what: str, nice: int = READ_NICE) -> Iterator[bool]:
    """Threads started within run at nice ``nice`` (a new thread inherits its creator's); the
    calling thread is back at its own afterwards. Yields whether the priority was granted.

    For threads the process does not start itself: a client opens its Zenoh session within,
    so that Zenoh's network threads, which carry its commands' replies and its clock probes,
    run at its reading priority."""
    tid = threading.get_native_id()
    before = os.getpriority(os.PRIO_PROCESS, tid)
    raised = raise_priority(what, nice, quiet=True)
    try:
        yield raised
    finally:
        if raised:
            os.setpriority(os.PRIO_PROCESS, tid, before)  # lowering one's own priority is always allowed
