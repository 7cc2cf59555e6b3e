"""A real chronyd serving NTP on loopback (or inside a test namespace), which never
touches the clock: unpacked by scripts/setup into .cache/chrony (never
installed as a service), started with ``-x`` (never adjust the clock) under
``setpriv`` with CAP_SYS_TIME removed from the bounding set, so it could not
even if it tried.
"""

from __future__ import annotations

import os
import shutil
import signal
import socket
import subprocess
import time
from pathlib import Path

REPO = Path(__file__).resolve().parents[2]
CHRONYD = REPO / ".cache" / "chrony" / "usr" / "sbin" / "chronyd"


def chronyd_missing_reason() -> str | None:
    if not CHRONYD.exists():
        return "chronyd is not unpacked (run scripts/setup)"
    if not shutil.which("setpriv"):
        return "setpriv is missing (util-linux)"
    if os.geteuid() != 0:
        return "chronyd needs root to bind and drop privileges"
    return None


def free_udp_port(host: str = "127.0.0.1") -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.bind((host, 0))
        return s.getsockname()[1]


class ChronyServer:
    """chronyd as an NTP server on ``address:port``; ``netns`` runs it inside a namespace."""

    def __init__(self, workdir: Path, *, address: str = "127.0.0.1", port: int | None = None, netns: str | None = None, allow: str | None = None) -> None:
        self.workdir = Path(workdir)
        self.address = address
        self.port = port or free_udp_port(address if netns is None else "127.0.0.1")
        self.netns = netns
        self.allow = allow or address
        self.proc: subprocess.Popen | None = None

    def _config(self) -> Path:
        d = self.workdir
        d.mkdir(parents=True, exist_ok=True)
        conf = d / "chronyd.conf"
        conf.write_text(
            "\n".join(
                [
                    f"port {self.port}",
                    f"bindaddress {self.address}",
                    f"allow {self.allow}",
                    "local stratum 8",
                    "cmdport 0",
                    f"bindcmdaddress {d}/chronyd.sock",
                    f"pidfile {d}/chronyd.pid",
                    f"driftfile {d}/chronyd.drift",
                    "",
                ]
            )
        )
        return conf

    def start(self, timeout: float = 10.0) -> "ChronyServer":
        cmd = ["setpriv", "--bounding-set=-sys_time", str(CHRONYD), "-x", "-d", "-u", "root", "-f", str(self._config())]
        if self.netns:
            cmd = ["ip", "netns", "exec", self.netns, *cmd]
        log = open(self.workdir / "chronyd.log", "wb")
        self.proc = subprocess.Popen(cmd, stdout=log, stderr=subprocess.STDOUT, start_new_session=True)
        log.close()
        self._wait_serving(timeout)
        return self

    def _wait_serving(self, timeout: float) -> None:
        import ntplib

        deadline = time.monotonic() + timeout
        last: Exception | None = None
        while time.monotonic() < deadline:
            if self.proc.poll() is not None:
                raise RuntimeError(f"chronyd exited with {self.proc.returncode}: {self.log()}")
            if self.netns:  # cannot query into the namespace from here: wait for its socket
                if self._listening_in_netns():
                    return
                time.sleep(0.05)
                continue
            try:
                ntplib.NTPClient().request(self.address, port=self.port, timeout=0.2)
                return
            except (ntplib.NTPException, OSError) as exc:
                last = exc
        self.stop()
        raise RuntimeError(f"chronyd did not answer on {self.address}:{self.port} within {timeout}s ({last}): {self.log()}")

    def _listening_in_netns(self) -> bool:
        out = subprocess.run(["ip", "netns", "exec", self.netns, "ss", "-uln"], capture_output=True, text=True).stdout
        return f"{self.address}:{self.port}" in out

    def log(self) -> str:
        try:
            return (self.workdir / "chronyd.log").read_text(errors="replace")[-2000:]
        except OSError:
            return ""

    def stop(self) -> None:
        if self.proc and self.proc.poll() is None:
            self.proc.send_signal(signal.SIGTERM)
            try:
                self.proc.wait(timeout=5)
            except subprocess.TimeoutExpired:
                self.proc.kill()
                self.proc.wait()

    def __enter__(self) -> "ChronyServer":
        return self.start()

    def __exit__(self, *exc) -> None:
        self.stop()
