"""The Rubik cube driver and simulator on a real SocketCAN bus (vcan0).

This machine's kernel may have no CAN support, so these tests run inside a
virtual machine: ``python -m tests.vm_can --pytest-args "-m vcan tests"``
(see docs/can.md). The guest is slow: few tests, generous timeouts.
"""

from __future__ import annotations

import socket
import struct
import subprocess
import time
from pathlib import Path

import numpy as np
import pytest

from acq_clients.devices import DeviceState
from acq_clients.devices.rubik import RubikCube
from acq_wire.rubik import load_layout
from replay.sim_rubik import RubikSimulator
from tests.test_rubik import SpySource, check_end_to_end, read_until, sample_values

CHANNEL = "vcan0"
pytestmark = [
    pytest.mark.vcan,
    pytest.mark.timeout(900),
    pytest.mark.skipif(
        not Path(f"/sys/class/net/{CHANNEL}").exists(),
        reason=f"no SocketCAN {CHANNEL} interface here: run `python -m tests.vm_can` (boots a VM that has one)",
    ),
]
LAYOUT = load_layout()
_CAN_FRAME = struct.Struct("=IB3x8s")  # struct can_frame


def raw_send(sock: socket.socket, can_id: int, data: bytes, flags: int = 0) -> None:
    sock.send(_CAN_FRAME.pack(can_id | flags, len(data), data.ljust(8, b"\0")))


def raw_sample(sock: socket.socket, frames) -> None:
    for msg, data in frames:
        raw_send(sock, msg.frame_id, data)


def test_vcan_driver_and_simulator_end_to_end():
    # 25 Hz = 450 frames/s: sender and receiver share one slow guest CPU and one GIL
    source = SpySource()
    sim = RubikSimulator.open(rate_hz=25, source=source, interface="socketcan", channel=CHANNEL,
                              keep_send_times=True)
    assert sim.driver_config == {"interface": "socketcan", "channel": CHANNEL}
    cube = RubikCube(**sim.driver_config, rate_hz=25)
    try:
        cube.open()
        cube.start()
        sim.start()
        frames = read_until(cube, 50, timeout_s=120)
    finally:
        sim.stop()
        cube.close()
    assert sim.send_errors == 0
    check_end_to_end(sim, cube, source, frames)


def test_vcan_malformed_frames_from_a_raw_socket():
    # cycles are told apart by repeated frames only: the guest is too slow for a silence rule
    cube = RubikCube(interface="socketcan", channel=CHANNEL, cycle_gap_s=0)
    samples = [sample_values(100 + k) for k in range(5)]
    sock = socket.socket(socket.AF_CAN, socket.SOCK_RAW, socket.CAN_RAW)
    try:
        sock.bind((CHANNEL,))
        cube.open()
        cube.start()
        raw_sample(sock, LAYOUT.encode(samples[0]))
        raw_send(sock, 0x123, bytes(8))  # unknown id
        raw_send(sock, 0x7F4, bytes(8), socket.CAN_EFF_FLAG)  # a cube id, but 29-bit
        raw_send(sock, 0x7B9, bytes(3))  # wrong length
        raw_send(sock, 0x7B9, struct.pack("<4H", 1, 2, 3, 0x1000))  # 4096 is not 12-bit
        raw_send(sock, 0x7B9, b"", socket.CAN_RTR_FLAG)  # remote frame
        raw_send(sock, 0x040, bytes(8), socket.CAN_ERR_FLAG)  # error frame: bus off
        frames1 = LAYOUT.encode(samples[1])
        raw_sample(sock, frames1[:10])
        raw_send(sock, 0x7FF, bytes(2))  # in the middle of a sample
        raw_sample(sock, frames1[10:])
        frames2 = LAYOUT.encode(samples[2])
        raw_sample(sock, frames2[:12] + frames2[13:])  # RED_V4 lost
        raw_sample(sock, LAYOUT.encode(samples[3]))
        raw_sample(sock, LAYOUT.encode(samples[4]))
        frames = read_until(cube, 4, timeout_s=60)
    finally:
        sock.close()
        cube.close()
    taxels = [f for f in frames if f.stream == "rubik/taxels"]
    assert [f.seq for f in taxels] == [0, 1, 3, 4]
    for f, k in zip(taxels, [0, 1, 3, 4]):
        np.testing.assert_array_equal(f.values, LAYOUT.split(samples[k])["rubik/taxels"])
    assert cube.stats.parse_errors == 7 and cube.stats.dropped == 1 and cube.incomplete == 1


def _link(state: str) -> None:
    subprocess.run(["ip", "link", "set", CHANNEL, state], check=True, timeout=60)


def test_vcan_link_down_is_a_disconnect_and_the_driver_comes_back():
    sim = RubikSimulator.open(rate_hz=50, interface="socketcan", channel=CHANNEL)
    cube = RubikCube(**sim.driver_config, rate_hz=50)
    cube.retry_interval_s = 0.2
    try:
        cube.open()
        cube.start()
        sim.start()
        assert read_until(cube, 5, timeout_s=60)
        _link("down")
        deadline = time.monotonic() + 60
        while cube.state != DeviceState.LOST and time.monotonic() < deadline:
            cube.read(0.1)
        assert cube.state == DeviceState.LOST, "no disconnect seen when vcan0 went down"
        assert "went down" in cube.stats.last_error
        _link("up")
        frames = read_until(cube, 5, timeout_s=120)
    finally:
        _link("up")
        sim.stop()
        cube.close()
    assert cube.stats.reconnects >= 1
    assert sum(f.stream == "rubik/taxels" for f in frames) >= 5
