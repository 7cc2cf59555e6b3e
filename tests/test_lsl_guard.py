"""The guard every LSL program of the tests and benchmarks starts behind (bench/lsl_netns.py):
it refuses to start anything where a packet could leave the machine."""

from __future__ import annotations

import os
import subprocess
import sys

import pytest

from bench.lsl_netns import LslNamespace, interfaces
from tests.support.lsl_ns import require_lsl_netns
from tests.support.zenoh_router import REPO


def test_the_guard_refuses_the_host_namespace():
    if interfaces() == ["lo"]:
        pytest.skip("this namespace has only lo: nothing to refuse")
    out = subprocess.run([sys.executable, "-m", "bench.lsl_netns", sys.executable, "-c", "print('started')"],
                         capture_output=True, text=True, cwd=REPO, env={**os.environ, "LSLAPICFG": ""})
    assert out.returncode == 3 and "started" not in out.stdout
    assert "refusing to start LSL" in out.stderr and "besides lo" in out.stderr


@pytest.mark.netns
def test_the_guard_runs_programs_only_in_a_loopback_namespace_with_the_narrow_config(tmp_path):
    require_lsl_netns()
    with LslNamespace(tmp_path) as ns:
        ok = ns.run([sys.executable, "-c", "import socket; print([n for _, n in socket.if_nameindex()])"],
                    capture_output=True, text=True, cwd=REPO)
        assert ok.returncode == 0 and ok.stdout.strip() == "['lo']", ok.stderr
        no_cfg = subprocess.run(ns.guarded(["true"]), capture_output=True, text=True, cwd=REPO,
                                env={**os.environ, "LSLAPICFG": ""})
        assert no_cfg.returncode == 3 and "LSLAPICFG" in no_cfg.stderr
        name = ns.name
    assert name not in subprocess.run(["ip", "netns", "list"], capture_output=True, text=True).stdout
