"""Zenoh test fixtures: a real router on 127.0.0.1 at a random port, scouting off,
client sessions connected to it, and helpers to run ``handle`` processes.

Every session opened here is closed, and every process started is ended by
its pid, also when a test fails.
"""

from __future__ import annotations

from collections.abc import Callable, Iterator

import pytest

from acq_common.zenoh_config import ZenohSettings
from replay.processes import REPO, Proc, endpoint, free_port, wait_until  # noqa: F401 (the tests' names for them)


@pytest.fixture
def router_endpoint() -> str:
    return endpoint()


@pytest.fixture
def zrouter(router_endpoint) -> Iterator:
    """A bare Zenoh router session (for protocol tests without a coordinator)."""
    import zenoh

    conf = ZenohSettings(listen=[router_endpoint]).router_config()
    with zenoh.open(conf) as s:
        yield s


@pytest.fixture
def zclient(router_endpoint, zrouter) -> Iterator:
    """A client-mode session connected to :func:`zrouter`."""
    import zenoh

    conf = ZenohSettings(connect=[router_endpoint]).client_config(wait=False)
    with zenoh.open(conf) as s:
        yield s


@pytest.fixture
def procs() -> Iterator[Callable[..., Proc]]:
    """Start ``handle`` processes; all are ended at teardown."""
    started: list[Proc] = []

    def start(args: list[str], log_path: str, env: dict[str, str] | None = None, preexec_fn=None,
              wrap: list[str] | None = None) -> Proc:
        p = Proc(args, log_path, env, preexec_fn, wrap)
        started.append(p)
        return p

    yield start
    for p in reversed(started):
        try:
            p.close()
        except AssertionError:
            pass


class Lab:
    """A coordinator process and client processes (CyberGlove simulators on ptys in this process)."""

    def __init__(self, tmp_path, start: Callable[..., Proc], *, rate_hz: float = 100.0) -> None:
        self.tmp = tmp_path
        self.start = start
        self.rate_hz = rate_hz
        self.endpoint = endpoint()
        self.server_dir = str(tmp_path / "server")
        self.server: Proc | None = None
        self.clients: dict[str, Proc] = {}
        self.sims: dict[str, object] = {}
        self._n = 0

    def start_server(self, *extra: str, session: str | None = "s1") -> Proc:
        self._n += 1
        args = ["server", "--listen", self.endpoint, "--data", self.server_dir, *extra]
        if session:
            args += ["--session", session]
        self.server = self.start(args, str(self.tmp / f"server-{self._n}.log"))
        self.server.wait_log("coordinator ready")
        return self.server

    def start_client(self, cid: str, *extra: str, env: dict[str, str] | None = None, wait: bool = True,
                     connect: str | None = None, preexec_fn: Callable[[], None] | None = None) -> Proc:
        from replay.simulators import open_simulator

        if cid not in self.sims:
            self.sims[cid] = open_simulator("cyberglove", rate_hz=self.rate_hz).start()
        port = self.sims[cid].driver_config["port"]
        self._n += 1
        args = ["client", "cyberglove", "--id", cid, "--connect", connect or self.endpoint,
                "--data", self.client_dir(cid), "--port", port, "--probe-period", "1", *extra]
        p = self.clients[cid] = self.start(args, str(self.tmp / f"{cid}-{self._n}.log"), env, preexec_fn)
        if wait:
            p.wait_log("connected, device")
        return p

    def client_dir(self, cid: str) -> str:
        return str(self.tmp / f"client-{cid}")

    def close(self) -> None:
        for p in [*self.clients.values(), self.server]:
            if p is not None:
                try:
                    p.close()
                except AssertionError:
                    pass
        for sim in self.sims.values():
            sim.stop()


@pytest.fixture
def lab(tmp_path, procs) -> Iterator[Lab]:
    lab = Lab(tmp_path, procs)
    try:
        yield lab
    finally:
        lab.close()


def handle(*args: str) -> tuple[int, str, str]:
    """Run a ``handle`` command in this process; return (exit code, stdout, stderr)."""
    import contextlib
    import io

    from acq_console.main import main

    out, err = io.StringIO(), io.StringIO()
    with contextlib.redirect_stdout(out), contextlib.redirect_stderr(err):
        code = main(list(args))
    return code, out.getvalue(), err.getvalue()


def cut_interval(t, period_ns: int) -> int:
    """One sample interval of a recording: the nominal period, or the largest interval seen
    (read-time stamps jitter on a loaded machine), plus 1 ms."""
    import numpy as np

    dt = np.diff(np.asarray(t))
    return max(period_ns, int(dt.max()) if len(dt) else 0) + 1_000_000


def first_instant(t, seq, period_ns: int, n: int = 200) -> int:
    """When the first sample was taken, without its read latency: the least-delayed of the
    first ``n`` stamps moved back along the device's sample grid (seq k at first + k periods)."""
    import numpy as np

    k = (np.asarray(seq[:n]) - seq[0]).astype(np.int64)
    return int(np.min(np.asarray(t[:n]) - k * period_ns))


def assert_cut(t, start: int, stop: int, period_ns: int, *, seq=None, tol_ns: int = 0, what: str = "") -> None:
    """Samples only inside ``[start, stop)`` (within ``tol_ns``, the clock-offset uncertainty);
    the first within one sample interval after the start, the last within one before the stop.

    With ``seq`` the first sample is judged by when it was taken (``first_instant``), not when
    it was read: on a loaded machine one late read stamps it well after the start although the
    device sampled it in time, and nothing else in the recording shows that delay.
    """
    interval = cut_interval(t, period_ns)
    assert start - tol_ns <= t[0], f"{what}: first sample {(t[0] - start) / 1e6:.2f} ms before the start"
    t0 = first_instant(t, seq, period_ns) if seq is not None else t[0]
    assert t0 < start + interval + tol_ns, f"{what}: first sample {(t0 - start) / 1e6:.2f} ms after the start"
    assert t[-1] < stop + tol_ns, f"{what}: last sample {(t[-1] - stop) / 1e6:.2f} ms after the stop"
    assert t[-1] > stop - interval - tol_ns, f"{what}: last sample {(stop - t[-1]) / 1e6:.2f} ms before the stop"
