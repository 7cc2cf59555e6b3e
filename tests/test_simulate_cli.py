"""``handle simulate``: a simulator process that a real driver connects to, stopped by Ctrl-C."""

from __future__ import annotations

import os
import re
import signal
import socket
import subprocess
import sys
import time

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from acq_clients.devices.cyberglove import CyberGlove
from acq_clients.devices.polhemus import Liberty
from acq_console.main import main
from replay.cli import client_command

REPO = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))


class SimProcess:
    """``handle simulate ...`` in a child process; always ended by the test."""

    def __init__(self, *args: str) -> None:
        self.proc = subprocess.Popen(
            [sys.executable, "-m", "acq_console.main", "simulate", *args],
            cwd=REPO, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
        )
        self.lines: list[str] = []

    def wait_for(self, pattern: str, timeout: float = 20.0) -> re.Match:
        deadline = time.monotonic() + timeout
        while time.monotonic() < deadline:
            line = self.proc.stdout.readline()  # the child flushes every line
            if not line:
                break
            self.lines.append(line)
            m = re.search(pattern, line)
            if m:
                return m
        raise AssertionError(f"no line matching {pattern!r}; got {self.lines}, stderr {self.proc.stderr.read()}")

    def interrupt(self, timeout: float = 10.0) -> int:
        self.proc.send_signal(signal.SIGINT)
        return self.proc.wait(timeout)

    def close(self) -> None:
        if self.proc.poll() is None:
            self.proc.kill()
            self.proc.wait()
        self.proc.stdout.close()
        self.proc.stderr.close()


@pytest.fixture
def simulate():
    procs: list[SimProcess] = []

    def start(*args: str) -> SimProcess:
        p = SimProcess(*args)
        procs.append(p)
        return p

    yield start
    for p in procs:
        p.close()


def read_frames(dev, n: int, timeout: float = 10.0) -> list:
    frames = []
    deadline = time.monotonic() + timeout
    while len(frames) < n and time.monotonic() < deadline:
        frames += dev.read(0.1)
    assert len(frames) >= n
    return frames


@pytest.mark.parametrize("device,driver,rate", [("cyberglove", CyberGlove, "50"), ("polhemus", Liberty, "120")])
def test_simulate_serves_a_pty_until_ctrl_c(simulate, device, driver, rate):
    sim = simulate(device, "--rate", rate, "--pty")
    m = sim.wait_for(rf"connect with: handle client {device} --port (\S+)")
    port = m.group(1)
    assert os.path.exists(port)
    with driver(port=port) as dev:
        dev.start()
        frames = read_frames(dev, 20)
        assert all(np.asarray(f.values).size for f in frames)
        assert dev.stats.parse_errors == 0
    assert sim.interrupt() == 0
    assert "simulator stopped after" in sim.proc.stdout.read()


def test_simulator_options_pass_through(simulate):
    sim = simulate("polhemus", "--option", "stations=[2,5]")
    port = sim.wait_for(r"--port (\S+)").group(1)
    with Liberty(port=port) as dev:
        assert dev.active == (2, 5)
    assert sim.interrupt() == 0


def test_simulate_on_a_url(simulate):
    with socket.create_server(("127.0.0.1", 0)) as server:
        server.settimeout(20)
        port = server.getsockname()[1]
        sim = simulate("cyberglove", "--port", f"socket://127.0.0.1:{port}")
        conn, _ = server.accept()
        with conn:
            sim.wait_for(r"connect with: handle client cyberglove --port")
            conn.settimeout(5)
            conn.sendall(b"?N")
            reply = b""
            while not reply.endswith(b"\x00"):
                reply += conn.recv(16)
            assert reply == b"?N\x16\x00"
        assert sim.interrupt() == 0


def test_simulate_can_device_on_a_named_bus(simulate):
    sim = simulate("rubik", "--can-interface", "virtual", "--can-channel", "cli-test")
    sim.wait_for(r"connect with: handle client rubik --can-interface virtual --can-channel cli-test")
    assert sim.interrupt() == 0


def test_wrong_link_options_are_clear_errors(capsys):
    assert main(["simulate", "rubik", "--pty"]) == 1
    assert "rubik is a CAN device" in capsys.readouterr().err
    assert main(["simulate", "polhemus", "--can-channel", "vcan0"]) == 1
    assert "polhemus is a serial device" in capsys.readouterr().err
    assert main(["simulate", "polhemus", "--rate", "-3"]) == 1
    assert "--rate must be positive" in capsys.readouterr().err
    assert main(["simulate", "cyberglove", "--option", "wings=2", "--seconds", "0"]) == 1
    assert "cannot start the cyberglove simulator" in capsys.readouterr().err
    assert main(["simulate", "cyberglove", "--option", "novalue"]) == 1
    assert "KEY=VALUE" in capsys.readouterr().err
    with pytest.raises(SystemExit):
        main(["simulate", "nosuchdevice"])


def test_client_command_line():
    assert client_command("cyberglove", {"port": "/dev/pts/7"}) == "handle client cyberglove --port /dev/pts/7"
    assert client_command("rubik", {"interface": "socketcan", "channel": "vcan0", "dbc": "my cube.dbc"}) == (
        "handle client rubik --can-interface socketcan --can-channel vcan0 --option 'dbc=my cube.dbc'"
    )


@settings(suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(st.lists(st.tuples(st.integers(0, 2**62), st.integers(0, 2**62)), max_size=50))
def test_a_truth_file_reads_back_what_was_written(tmp_path_factory, truth):
    """``--truth``'s CSV (``seq,t_ns``) as the benchmarks read it back: the same numbers, empty included."""
    from replay.cli import read_truth, write_truth

    path = str(tmp_path_factory.mktemp("truth") / "t.csv")
    write_truth(path, truth)
    got = read_truth(path)
    assert got.shape == (len(truth), 2) and got.dtype == np.int64
    assert got.tolist() == [list(row) for row in truth]


def test_a_truth_file_that_is_not_one_says_so(tmp_path):
    from acq_common.errors import SimulateError
    from replay.cli import read_truth

    path = tmp_path / "t.csv"
    path.write_text("seq,t_ns\n1,two\n")
    with pytest.raises(SimulateError, match="cannot read the truth file"):
        read_truth(str(path))
