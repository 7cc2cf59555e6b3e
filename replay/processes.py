"""Programs of this checkout run as child processes, for the local lab's tests and benchmarks.

:class:`Proc` runs ``handle`` with its output in a log file and ends it by its
pid; :func:`endpoint` names a free loopback port. Nothing here opens a port to
anything but 127.0.0.1.
"""

from __future__ import annotations

import os
import signal
import socket
import subprocess
import sys
import time
from collections.abc import Callable

REPO = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))


def free_port() -> int:
    """A TCP port on 127.0.0.1 that was free a moment ago."""
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def endpoint(port: int | None = None, proto: str = "tcp") -> str:
    return f"{proto}/127.0.0.1:{port or free_port()}"


def wait_until(pred: Callable[[], bool], timeout: float, what: str, poll: float = 0.02) -> None:
    """Poll ``pred`` until true, or fail the test saying what did not happen."""
    deadline = time.monotonic() + timeout
    while not pred():
        if time.monotonic() > deadline:
            raise AssertionError(f"timed out after {timeout:g} s waiting for {what}")
        time.sleep(poll)


class Proc:
    """A ``handle`` subprocess with its log, ended by pid."""

    def __init__(self, args: list[str], log_path: str, env: dict[str, str] | None = None,
                 preexec_fn: Callable[[], None] | None = None, wrap: list[str] | None = None) -> None:
        self.args = args
        self.log_path = log_path
        self._log = open(log_path, "wb")
        full_env = {**os.environ, "PYTHONUNBUFFERED": "1", **(env or {})}
        # ``wrap`` runs it through another command that execs it (``ip netns exec NS``): same pid
        self.p = subprocess.Popen([*(wrap or []), sys.executable, "-m", "acq_console.main", *args], cwd=REPO,
                                  stdout=self._log, stderr=subprocess.STDOUT, env=full_env,
                                  preexec_fn=preexec_fn)

    @property
    def pid(self) -> int:
        return self.p.pid

    def log(self) -> str:
        with open(self.log_path, "rb") as f:
            return f.read().decode("utf-8", "replace")

    def wait_log(self, text: str, timeout: float = 15.0) -> None:
        wait_until(lambda: text in self.log() or self.p.poll() is not None, timeout, f"{text!r} in the log")
        if text not in self.log():
            raise AssertionError(f"process exited ({self.p.returncode}) before logging {text!r}:\n{self.log()}")

    def kill(self) -> None:
        if self.p.poll() is None:
            os.kill(self.p.pid, signal.SIGKILL)
        self.p.wait(timeout=10)

    def terminate(self, timeout: float = 30.0) -> int:  # past the server's 20 s shutdown grace
        if self.p.poll() is None:
            os.kill(self.p.pid, signal.SIGTERM)
        try:
            return self.p.wait(timeout=timeout)
        except subprocess.TimeoutExpired:
            self.kill()
            raise AssertionError(f"{self.args[:2]} did not exit on SIGTERM:\n{self.log()}") from None

    def close(self) -> None:
        try:
            if self.p.poll() is None:
                self.terminate()
        finally:
            self._log.close()


HOST_LOOP_STEPS = 10**7


def host_loop_s() -> float:
    """Seconds a fresh interpreter takes for an empty loop of :data:`HOST_LOOP_STEPS` steps, best
    of three: the host's own speed, printed beside timing results. A virtual machine whose host
    has other work slows down by a factor of two or three without any process of its own
    using more processor (docs/results/bench_live.md); this tells such a run apart."""
    code = f"import time; t = time.perf_counter()\nfor _ in range({HOST_LOOP_STEPS}): pass\nprint(time.perf_counter() - t)"
    runs = [float(subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True).stdout)
            for _ in range(3)]
    return min(runs)


class BusyProcesses:
    """``n`` processes that each keep one core busy (``python3 -c 'while True: pass'``), for
    timing claims that must hold on a loaded machine. ``with BusyProcesses(2):``; each is
    ended by its pid when the block ends, whatever happened inside it."""

    def __init__(self, n: int) -> None:
        self.n = n
        self.procs: list[subprocess.Popen] = []

    def __enter__(self) -> "BusyProcesses":
        try:
            for _ in range(self.n):
                self.procs.append(subprocess.Popen([sys.executable, "-c", "while True: pass"],
                                                   stdin=subprocess.DEVNULL))
        except BaseException:
            self.__exit__()
            raise
        return self

    def __exit__(self, *exc) -> None:
        for p in self.procs:
            if p.poll() is None:
                p.kill()
        for p in self.procs:
            p.wait()
        self.procs.clear()
