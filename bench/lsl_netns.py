"""LSL for tests and benchmarks: only inside a network namespace that has nothing but loopback.

LSL finds streams by multicast and broadcast. The tests and benchmarks of this project
run every LSL program inside a namespace of their own (:class:`LslNamespace`: ``ip netns
add``, ``lo`` up, no other interface), with an ``lsl_api.cfg`` (:data:`LSL_API_CFG`) that
limits LSL to that loopback, so no LSL packet can leave the machine.

Every such program is started through the guard (``python -m bench.lsl_netns PROGRAM
ARGS...``, what :meth:`LslNamespace.guarded` builds): it refuses to start anything when the
namespace it runs in has any interface other than ``lo`` or when ``LSLAPICFG`` does not
name the loopback-only configuration, then execs the program. The product itself keeps
LSL's own defaults (docs/lsl.md).
"""

from __future__ import annotations

import os
import shutil
import socket
import subprocess
import sys
import uuid
from pathlib import Path

LSL_API_CFG = """\
[ports]
IPv6 = disable
[multicast]
ResolveScope = machine
MachineAddresses = {127.0.0.1}
[lab]
KnownPeers = {127.0.0.1}
"""
PREFIX = "hlsl"  # namespace names: hlsl-<pid>-<random>


class NotLoopbackOnly(RuntimeError):
    """LSL asked to start where a packet could leave the machine."""


def interfaces() -> list[str]:
    """The network interfaces of the namespace this process runs in."""
    return [name for _, name in socket.if_nameindex()]


def require_loopback_only() -> None:
    """Refuse unless this namespace has only ``lo`` and LSL is configured for it alone."""
    others = [n for n in interfaces() if n != "lo"]
    if others:
        raise NotLoopbackOnly(f"refusing to start LSL: this network namespace has interfaces {others} "
                              "besides lo (LSL runs in tests only in a loopback-only namespace)")
    cfg = os.environ.get("LSLAPICFG", "")
    if not cfg or not os.path.isfile(cfg) or "ResolveScope = machine" not in Path(cfg).read_text():
        raise NotLoopbackOnly("refusing to start LSL: LSLAPICFG does not name a loopback-only lsl_api.cfg")


def missing_reason() -> str | None:
    """Why LSL namespaces cannot be made here (None: they can)."""
    if os.geteuid() != 0:
        return "network namespaces need root"
    if not shutil.which("ip"):
        return "iproute2 (ip) is missing"
    try:
        import pylsl  # noqa: F401 - only whether it imports (liblsl loads; nothing starts)
    except ImportError as exc:
        return f"pylsl is not installed: {exc}"
    return None


def _ip(*args: str) -> None:
    res = subprocess.run(["ip", *args], capture_output=True, text=True)
    if res.returncode != 0:
        raise RuntimeError(f"ip {' '.join(args)}: {res.stderr.strip()}")


class LslNamespace:
    """A network namespace with only ``lo`` up, and the LSL configuration for it.

    Use as a context manager: the namespace is deleted on exit, also after a failure.
    ``env`` holds ``LSLAPICFG`` for the programs started in it.
    """

    def __init__(self, folder: str | os.PathLike) -> None:
        self.name = f"{PREFIX}-{os.getpid()}-{uuid.uuid4().hex[:5]}"
        self.folder = Path(folder)
        self.cfg = self.folder / "lsl_api.cfg"
        self.env = {"LSLAPICFG": str(self.cfg)}
        self._made = False

    def __enter__(self) -> "LslNamespace":
        try:
            self.up()
        except BaseException:
            self.close()
            raise
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    def up(self) -> None:
        self.folder.mkdir(parents=True, exist_ok=True)
        self.cfg.write_text(LSL_API_CFG)
        _ip("netns", "add", self.name)
        self._made = True
        _ip("-n", self.name, "link", "set", "lo", "up")
        links = subprocess.run(["ip", "-n", self.name, "-o", "link"], capture_output=True, text=True, check=True)
        names = [line.split(":")[1].strip() for line in links.stdout.splitlines() if line.strip()]
        if names != ["lo"]:
            raise NotLoopbackOnly(f"namespace {self.name} has interfaces {names}, not only lo")

    def cmd(self, argv: list[str]) -> list[str]:
        """``argv`` run inside the namespace (no guard: for programs that do not use LSL)."""
        return ["ip", "netns", "exec", self.name, *argv]

    def guarded(self, argv: list[str]) -> list[str]:
        """``argv`` run inside the namespace behind the guard (for every program that may use LSL)."""
        return self.cmd([sys.executable, "-m", "bench.lsl_netns", *argv])

    def popen(self, argv: list[str], **kw) -> subprocess.Popen:
        env = {**os.environ, **self.env, **(kw.pop("env", None) or {})}
        return subprocess.Popen(self.guarded(argv), env=env, **kw)

    def run(self, argv: list[str], **kw) -> subprocess.CompletedProcess:
        env = {**os.environ, **self.env, **(kw.pop("env", None) or {})}
        return subprocess.run(self.guarded(argv), env=env, **kw)

    def close(self) -> None:
        if self._made:
            subprocess.run(["ip", "netns", "del", self.name], capture_output=True)
            self._made = False


def main(argv: list[str]) -> int:
    """The guard: check the namespace, then exec ``argv`` (same pid, same namespace)."""
    if not argv:
        print("usage: python -m bench.lsl_netns PROGRAM [ARGS...]", file=sys.stderr)
        return 2
    try:
        require_loopback_only()
    except NotLoopbackOnly as exc:
        print(f"lsl_netns: {exc}", file=sys.stderr)
        return 3
    os.execvp(argv[0], argv)
    return 0  # not reached


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
