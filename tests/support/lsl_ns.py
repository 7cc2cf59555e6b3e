"""A lab whose every process runs in one loopback-only network namespace, for the LSL tests.

``LslLab`` makes the namespace (bench/lsl_netns.py: ``lo`` up and nothing else, an
lsl_api.cfg limited to 127.0.0.1), and starts in it, each behind the guard that refuses
to run where another interface exists: the coordinator, the clients (the CyberGlove's
simulator holds a pty in this process: a pty is no network object), the simulated LSL
outlets and the operator commands. Everything is ended by pid and the namespace deleted
on close, also after a failure.
"""

from __future__ import annotations

import json
import subprocess
import sys
import time
from pathlib import Path

import pytest

from bench.lsl_netns import LslNamespace, missing_reason
from replay.processes import REPO, Proc, free_port, wait_until

SESSION = "s1"


def require_lsl_netns() -> None:
    """Skip (with the reason) where LSL namespaces cannot be made."""
    reason = missing_reason()
    if reason:
        pytest.skip(reason)


class LslLab:
    """Coordinator, clients and LSL outlets in one loopback-only namespace."""

    def __init__(self, tmp: Path) -> None:
        self.tmp = Path(tmp)
        self.ns = LslNamespace(self.tmp / "lsl")
        self.endpoint = f"tcp/127.0.0.1:{free_port()}"  # the namespace's own loopback
        self.procs: list[Proc] = []
        self.outlets: list[subprocess.Popen] = []
        self.sims: list[object] = []

    def __enter__(self) -> "LslLab":
        self.ns.__enter__()
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    def _wrap(self) -> list[str]:
        # Proc appends "python -m acq_console.main ARGS" to this: the guard execs it in the namespace
        return self.ns.guarded([])

    def handle(self, args: list[str], log_name: str) -> Proc:
        p = Proc(args, str(self.tmp / log_name), env=self.ns.env, wrap=self._wrap())
        self.procs.append(p)
        return p

    def start_server(self) -> Proc:
        p = self.handle(["server", "--listen", self.endpoint, "--data", str(self.tmp / "server"),
                         "--session", SESSION], "server.log")
        p.wait_log("coordinator ready", timeout=30)
        return p

    def client_dir(self, cid: str) -> Path:
        return self.tmp / f"client-{cid}"

    def start_glove(self, cid: str = "glove", rate_hz: float = 100.0, *extra: str) -> Proc:
        return self.start_device("cyberglove", cid, rate_hz, *extra)

    def start_device(self, device: str, cid: str, rate_hz: float, *extra: str) -> Proc:
        """A client of ``device`` whose simulator holds a pty in this process."""
        from replay.simulators import open_simulator

        sim = open_simulator(device, rate_hz=rate_hz).start()
        self.sims.append(sim)
        p = self.handle(["client", device, "--id", cid, "--connect", self.endpoint, "--data",
                         str(self.client_dir(cid)), "--port", sim.driver_config["port"], "--rate", f"{rate_hz:g}",
                         "--probe-period", "1", *extra], f"{cid}.log")
        p.wait_log("connected, device", timeout=30)
        return p

    def start_lsl_client(self, cid: str, predicate: str, *extra: str) -> Proc:
        p = self.handle(["client", "lsl", "--id", cid, "--stream", predicate, "--connect", self.endpoint,
                         "--data", str(self.client_dir(cid)), "--probe-period", "1", *extra], f"{cid}.log")
        p.wait_log("connected, device", timeout=30)
        return p

    def start_outlet(self, *args: str, log_name: str = "outlet.log") -> subprocess.Popen:
        """``python -m replay.sim_lsl ARGS`` in the namespace; returns once it streams."""
        log = open(self.tmp / log_name, "ab")
        p = self.ns.popen([sys.executable, "-m", "replay.sim_lsl", *args], cwd=REPO, stdout=log,
                          stderr=subprocess.STDOUT, env={"PYTHONUNBUFFERED": "1"})
        log.close()
        self.outlets.append(p)
        wait_until(lambda: b"streaming from" in (self.tmp / log_name).read_bytes() or p.poll() is not None, 30,
                   "the LSL outlet to start")
        assert p.poll() is None, (self.tmp / log_name).read_text()
        return p

    def stop_outlet(self, p: subprocess.Popen) -> None:
        if p.poll() is None:
            p.terminate()
        p.wait(timeout=10)

    def operator(self, *args: str, timeout: float = 60) -> subprocess.CompletedProcess:
        return self.ns.run([sys.executable, "-m", "acq_console.main", *args, "--connect", self.endpoint],
                           capture_output=True, text=True, cwd=REPO, timeout=timeout)

    def status(self) -> dict:
        out = self.operator("status", "--json", "--timeout", "10")
        return json.loads(out.stdout) if out.returncode == 0 and out.stdout.strip() else {}

    def client(self, cid: str) -> dict:
        return (self.status().get("clients") or {}).get(cid) or {}

    def wait_client(self, cid: str, pred, timeout: float, what: str) -> dict:
        found: dict = {}

        def ok() -> bool:
            found.clear()
            found.update(self.client(cid))
            return bool(pred(found))
        wait_until(ok, timeout, f"{cid}: {what}", poll=0.3)
        return found

    def close(self) -> None:
        try:
            for p in self.outlets:
                if p.poll() is None:
                    p.kill()
                p.wait(timeout=10)
            for p in reversed(self.procs):
                try:
                    p.close()
                except AssertionError:
                    pass
            for sim in self.sims:
                sim.stop()
        finally:
            self.ns.close()


def run_counts(client: dict) -> dict[str, int]:
    """Samples written so far in the open run, per stream, from a client's status."""
    run = ((client or {}).get("status") or {}).get("run") or {}
    return {k: v.get("count", 0) for k, v in (run.get("counts") or {}).items()}


def epoch_now() -> int:
    """An epoch for a simulated outlet: its sample 0 is now."""
    return time.time_ns()


__all__ = ["LslLab", "require_lsl_netns", "run_counts", "epoch_now", "SESSION"]
