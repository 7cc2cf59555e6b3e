"""Lab hosts in Linux network namespaces, joined by a bridge.

``LabNetwork(["coord", "c1", "c2"])`` makes one namespace per host plus a
"switch" namespace holding a bridge; each host gets a veth into the switch and
an address in a private /24 that exists only inside these namespaces. Before
anything else, a blackhole route for that /24 is added in the host namespace,
so a mistaken send from the host can never leave through the default route.
Everything is removed on ``close()`` (also after failures: use it as a context
manager).
"""

from __future__ import annotations

import os
import shutil
import subprocess
import time
import uuid


def netns_missing_reason() -> str | None:
    if os.geteuid() != 0:
        return "network namespaces need root"
    if not shutil.which("ip"):
        return "iproute2 (ip) is missing"
    probe = f"hprobe{uuid.uuid4().hex[:6]}"
    made = subprocess.run(["ip", "netns", "add", probe], capture_output=True, text=True)
    if made.returncode != 0:
        return f"cannot create network namespaces here: {made.stderr.strip()}"
    subprocess.run(["ip", "netns", "del", probe], capture_output=True)
    return None


def _ip(*args: str) -> None:
    res = subprocess.run(["ip", *args], capture_output=True, text=True)
    if res.returncode != 0:
        raise RuntimeError(f"ip {' '.join(args)}: {res.stderr.strip()}")


class LabNetwork:
    """Namespaced hosts on one private /24 (``subnet`` like ``"10.231.7"``)."""

    def __init__(self, hosts: list[str], *, subnet: str = "10.231.7") -> None:
        self.tag = uuid.uuid4().hex[:5]
        self.subnet = subnet
        self.switch = f"hsw-{self.tag}"
        self.ns = {h: f"h{self.tag}-{h}" for h in hosts}
        self.addr = {h: f"{subnet}.{i + 10}" for i, h in enumerate(hosts)}
        self._blackhole = False
        self._made: list[str] = []

    def __enter__(self) -> "LabNetwork":
        try:
            self.up()
        except BaseException:
            self.close()
            raise
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    def up(self) -> None:
        _ip("route", "add", "blackhole", f"{self.subnet}.0/24")
        self._blackhole = True
        self._add_ns(self.switch)
        _ip("-n", self.switch, "link", "add", "br0", "type", "bridge")
        _ip("-n", self.switch, "link", "set", "br0", "up")
        for i, (host, ns) in enumerate(self.ns.items()):
            self._add_ns(ns)
            _ip("-n", ns, "link", "set", "lo", "up")
            # veth pair created inside the host namespace, peer moved to the switch
            _ip("-n", ns, "link", "add", "eth0", "type", "veth", "peer", "name", f"p{i}", "netns", self.switch)
            _ip("-n", self.switch, "link", "set", f"p{i}", "master", "br0")
            _ip("-n", self.switch, "link", "set", f"p{i}", "up")
            _ip("-n", ns, "addr", "add", f"{self.addr[host]}/24", "dev", "eth0")
            _ip("-n", ns, "link", "set", "eth0", "up")

    def _add_ns(self, name: str) -> None:
        _ip("netns", "add", name)
        self._made.append(name)

    def port_of(self, host: str) -> str:
        return f"p{list(self.ns).index(host)}"

    def cut(self, host: str) -> None:
        """Cut the host's cable (at the switch end: the host sees no carrier change)."""
        _ip("-n", self.switch, "link", "set", self.port_of(host), "down")

    def mend(self, host: str) -> None:
        """Plug the cable back in; returns once both ends carry traffic again (the kernel takes
        a carrier change into effect up to a second later, and drops what is sent until then)."""
        _ip("-n", self.switch, "link", "set", self.port_of(host), "up")
        self._wait_up(self.switch, self.port_of(host), "bridge_slave state forwarding")
        self._wait_up(self.ns[host], "eth0")

    @staticmethod
    def _wait_up(ns: str, dev: str, also: str = "", timeout: float = 5.0) -> None:
        deadline = time.monotonic() + timeout
        while True:
            out = subprocess.run(["ip", "-n", ns, "-o", "-d", "link", "show", "dev", dev], capture_output=True,
                                 text=True).stdout
            if " state UP " in out and also in out:
                return
            if time.monotonic() > deadline:
                raise RuntimeError(f"{ns} {dev} did not come up within {timeout:g} s: {out.strip()}")
            time.sleep(0.01)  # a kernel state to poll: no event to wait on from here

    def cmd(self, host: str, argv: list[str]) -> list[str]:
        """``argv`` run inside the host's namespace."""
        return ["ip", "netns", "exec", self.ns[host], *argv]

    def popen(self, host: str, argv: list[str], **kw) -> subprocess.Popen:
        return subprocess.Popen(self.cmd(host, argv), **kw)

    def run(self, host: str, argv: list[str], **kw) -> subprocess.CompletedProcess:
        return subprocess.run(self.cmd(host, argv), **kw)

    def close(self) -> None:
        for name in reversed(self._made):
            subprocess.run(["ip", "netns", "del", name], capture_output=True)
        self._made.clear()
        if self._blackhole:
            subprocess.run(["ip", "route", "del", "blackhole", f"{self.subnet}.0/24"], capture_output=True)
            self._blackhole = False
