"""The Grip driver against the bridge server (synthetic SDK backend) through a real pseudo-terminal."""

from __future__ import annotations

import os
import time

import numpy as np
import pytest

from acq_clients.devices import DeviceOpenError, DeviceReplyError, DeviceState, driver_class
from acq_clients.devices.tekscan import TekscanGrip
from acq_common.errors import BridgeError
from acq_synthetic.signals import SignalSource, sample_times
from acq_wire.framing import FrameDecoder
from acq_wire.link import SerialLink
from acq_wire.pty import PtyLink
from acq_wire.tekscan import TEKSCAN_FORMAT
from acq_wire.tekscan_bridge import BridgeServer
from replay.sim_tekscan import BLOCK, SyntheticBackend, TekscanBridgeSimulator
from replay.simulators import open_simulator
from tests.support.devices import assert_spread_back, drivers, read_until, simulators
from tests.support.zenoh_router import wait_until

STREAM = "tekscan/pressure"


@pytest.fixture
def sims():
    yield from simulators(TekscanBridgeSimulator)


@pytest.fixture
def devices():
    yield from drivers(TekscanGrip, opened=True)


def expected_values(source: SignalSource, rate_hz: float, seqs: list[int]) -> np.ndarray:
    """What the source gives for sample ``seq`` of the bridge's fixed-rate schedule."""
    blocks: dict[int, np.ndarray] = {}
    out = []
    for s in seqs:
        start = s - s % BLOCK
        if start not in blocks:
            blocks[start] = source.block(STREAM, sample_times(rate_hz, start, BLOCK))
        out.append(blocks[start][s - start])
    return np.stack(out)


@pytest.mark.parametrize("rate_hz", [500.0, 850.0])
def test_values_equal_the_source_at_rate_without_drops(sims, devices, rate_hz):
    sim = sims(rate_hz=rate_hz, source=SignalSource("tekscan", seed=3))
    dev = devices(rate_hz=rate_hz, **sim.driver_config)
    dev.start()
    n = int(rate_hz * 1.5)
    t0 = time.monotonic()
    frames = read_until(dev, lambda f: len(f) >= n)
    wall = time.monotonic() - t0
    dev.stop()
    assert len(frames) >= n
    seqs = [f.seq for f in frames]
    assert seqs == list(range(len(frames)))
    assert dev.stats.dropped == 0 and dev.stats.parse_errors == 0
    actual_rate = 1e6 / round(1e6 / rate_hz)
    got = np.stack([f.values for f in frames])
    assert got.dtype == np.uint8 and got.shape == (len(frames), 361)
    np.testing.assert_array_equal(got, expected_values(SignalSource("tekscan", seed=3), actual_rate, seqs))
    assert got.max() > 100  # the grasp cycle really presses
    # end to end rate: frames over the time they took to arrive (loose: a shared machine)
    assert len(frames) / wall == pytest.approx(actual_rate, rel=0.15)
    t = np.array([f.t_ns for f in frames])
    assert np.all(np.diff(t) > 0)


def test_identity_and_settings_reach_the_sdk_backend(sims, devices):
    sim = sims(rate_hz=200)
    dev = devices(rate_hz=100, sensitivity=7, equilibration="grip.equ", calibration="grip.cal", **sim.driver_config)
    assert dev.info["sensor"] == "grip0" and dev.info["serial"] == "SIM-GRIP-0001"
    assert dev.info["elements"] == "361" and dev.info["period_us"] == "10000"
    assert dev.info["sensitivity"] == "7"
    assert dev.info["equilibration"] == "grip.equ" and dev.info["calibration"] == "grip.cal"
    assert sim.backend.period_us == 10000 and sim.backend.sensitivity == 7
    assert sim.backend.files == {"equilibration": "grip.equ", "calibration": "grip.cal"}
    assert sim.backend.initialized and sim.backend.claimed == ("grip0", "")
    assert dev.describe()["sensitivity"] == 7


def test_commands_and_bad_commands(sims, devices):
    sim = sims()
    dev = devices(**sim.driver_config)
    assert dev.command("SENSORS") == "ids=grip0"
    assert dev.command("RATE 850") == "period_us=1176 rate_hz=850.34"
    assert dev.command("PERIOD 2000") == "2000"
    for line, message in [
        ("FROB", "unknown command"),
        ("SENS 41", "bad value: sensitivity must be 1..40, not 41"),
        ("SENS", "bad value"),
        ("PERIOD 100", "bad value: period must be 1176..1000000 us, not 100"),
        ("RATE fast", "bad value"),
        ("RATE -3", "bad value: rate must be positive"),
        ("EQU grip.txt", "grip.txt: not a .equ equilibration file"),
    ]:
        with pytest.raises(DeviceReplyError, match=message):
            dev.command(line)
    assert sim.period_us == 2000  # refused commands changed nothing
    decoded = FrameDecoder(TEKSCAN_FORMAT).feed(sim.answer(None))
    assert decoded[0].text == "? line too long"


def test_a_skipped_sequence_number_counts_as_dropped(sims, devices):
    sim = sims(rate_hz=500, skip_seqs=(5, 6, 40))
    dev = devices(rate_hz=500, **sim.driver_config)
    dev.start()
    frames = read_until(dev, lambda f: f and f[-1].seq >= 60)
    seqs = [f.seq for f in frames]
    assert 5 not in seqs and 6 not in seqs and 40 not in seqs
    assert seqs[:6] == [0, 1, 2, 3, 4, 7]
    assert dev.stats.dropped == 3


def test_sequence_numbers_unwrap_past_16_bits(sims, devices):
    sim = sims(rate_hz=850)
    dev = devices(rate_hz=850, **sim.driver_config)
    dev.start()
    first = read_until(dev, lambda f: len(f) >= 5)
    # The bridge's counter is about to wrap, as after 77 s at 850 Hz: the driver's bound on what
    # the bridge can have counted since its start is that of a stream started 80 s ago.
    # Its counter goes there in steps under half its range (a longer step is one back).
    dev.gate.start(dev.period_ns, now_ns=time.clock_gettime_ns(time.CLOCK_MONOTONIC_RAW) - 80_000_000_000)
    frames = []
    for target in (25000, 50000, 65536 - 20):
        sim.seq += target - (frames or first)[-1].seq
        frames += read_until(dev, lambda f: f and f[-1].seq >= target)
    frames += read_until(dev, lambda f: f and f[-1].seq >= 65536 + 10)
    seqs = [f.seq for f in first + frames]
    assert seqs == sorted(seqs) and seqs[-1] >= 65536 + 10
    assert 65535 in seqs and 65536 in seqs


def test_garbage_on_the_link_is_counted_and_frames_around_it_survive(sims, devices):
    sim = sims(rate_hz=500)
    dev = devices(rate_hz=500, **sim.driver_config)
    dev.start()
    read_until(dev, lambda f: len(f) >= 10)
    for _ in range(3):
        sim.inject(b"\x00\xff\x13" * 50)
        read_until(dev, lambda f: len(f) >= 5)
    frames = read_until(dev, lambda f: len(f) >= 10)
    assert dev.stats.parse_errors == 3
    assert dev.stats.dropped == 0
    assert "lost sync" in dev.stats.last_error
    sim.inject(TEKSCAN_FORMAT.encode_data(7, bytes(16)))  # a 4 x 4 pad's frame: well framed, wrong size
    frames += read_until(dev, lambda f: len(f) >= 10)
    assert dev.stats.parse_errors == 3 and dev.stats.rejected == {"length": 1}
    assert "without 361 elements" in dev.stats.last_error
    assert dev.stats.dropped == 0
    assert [f.seq for f in frames] == list(range(frames[0].seq, frames[0].seq + len(frames)))


def test_disappearing_port_goes_lost_then_reconnects(sims, devices, tmp_path):
    link = tmp_path / "ttyGRIP"  # like a /dev/serial/by-id symlink
    first = sims(rate_hz=500)
    os.symlink(first.link.where, link)
    dev = devices(rate_hz=500, port=str(link))
    dev.retry_interval_s = 0.05
    dev.start()
    before = read_until(dev, lambda f: len(f) >= 20)
    first.stop()  # the pty vanishes
    read_until(dev, lambda f: dev.state == DeviceState.LOST, timeout=5)
    assert dev.state == DeviceState.LOST
    assert "port gone" in dev.stats.last_error
    second = sims(rate_hz=500)
    os.replace(_symlink(tmp_path, second.link.where), link)
    after = read_until(dev, lambda f: len(f) >= 20, timeout=10)
    assert dev.state == DeviceState.STREAMING and dev.stats.reconnects == 1
    seqs = [f.seq for f in before + after]
    assert seqs == sorted(set(seqs))  # numbering continues across the reconnect
    assert second.streaming


def _symlink(folder, target: str) -> str:
    tmp = folder / "next-link"
    os.symlink(target, tmp)
    return str(tmp)


def test_port_that_does_not_speak_the_bridge_protocol():
    dev = TekscanGrip(port="loop://", reply_timeout=0.3)
    with pytest.raises(DeviceOpenError, match="loop:// does not answer like a tekscan"):
        dev.open()
    with pytest.raises(DeviceOpenError, match="no port given"):
        TekscanGrip().open()


def test_rate_outside_the_hardware_range():
    with pytest.raises(DeviceOpenError, match="rate 900"):
        TekscanGrip(port="loop://", rate_hz=900)


def test_bridge_reports_sdk_problems():
    with PtyLink() as pty:
        with pytest.raises(BridgeError, match="found no sensor"):
            BridgeServer(SerialLink(pty=pty), SyntheticBackend(sensors=0))
        with pytest.raises(BridgeError, match="no sensor 'left'"):
            BridgeServer(SerialLink(pty=pty), SyntheticBackend(sensors=2), sensor_id="left")
        server = BridgeServer(SerialLink(pty=pty), SyntheticBackend(sensors=2), sensor_id="grip1", map_file="grip.mp")
        assert server.identity["serial"] == "SIM-GRIP-0001-1" and server.identity["map"] == "grip.mp"


def test_simulator_table_and_driver_table_find_these_classes():
    sim = open_simulator("tekscan", rate_hz=850, keep_send_times=True)
    try:
        assert isinstance(sim, TekscanBridgeSimulator) and sim.period_us == 1176
        assert set(sim.driver_config) == {"port"}
    finally:
        sim.stop()
    assert driver_class("tekscan") is TekscanGrip


def test_replays_a_recording_at_its_own_timing(sims, devices):
    from formats.meta import Header
    from formats.recording import Recording, StreamData
    from replay.recorded import RecordedSource

    n = 120
    t_s = np.cumsum(np.random.default_rng(2).uniform(0.001, 0.003, n))  # jittery, about 500 Hz
    t_ns = 1_700_000_000_000_000_000 + np.rint(t_s * 1e9).astype(np.int64)
    values = SignalSource("tekscan", seed=4).block(STREAM, t_s)
    streams = {STREAM: StreamData(STREAM, t_ns, np.arange(n), values)}
    source = RecordedSource(Recording("grip.xml", "xml", Header(device="tekscan", streams=[STREAM]), streams=streams))
    sim = sims(source=source, schedule=source.schedule)
    dev = devices(**sim.driver_config)
    dev.start()
    frames = read_until(dev, lambda f: len(f) >= n)
    np.testing.assert_array_equal(np.stack([f.values for f in frames]), values)
    assert read_until(dev, lambda f: not sim.streaming, timeout=2) == []  # the schedule ran out, nothing more


def test_bridge_over_tcp_on_loopback(sims, devices):
    sim = sims(rate_hz=850, listen="127.0.0.1:0", source=SignalSource("tekscan", seed=6))
    assert sim.driver_config["port"].startswith("socket://127.0.0.1:")
    dev = devices(rate_hz=850, **sim.driver_config)
    dev.start()
    frames = read_until(dev, lambda f: len(f) >= 400)
    seqs = [f.seq for f in frames]
    assert seqs == list(range(len(frames))) and dev.stats.dropped == 0
    np.testing.assert_array_equal(
        np.stack([f.values for f in frames]), expected_values(SignalSource("tekscan", seed=6), 1e6 / 1176, seqs)
    )
    dev.close()  # the bridge drops this driver and accepts the next one
    again = devices(rate_hz=850, **sim.driver_config)
    assert again.info["serial"] == "SIM-GRIP-0001"
    again.start()
    assert len(read_until(again, lambda f: len(f) >= 50)) >= 50
    sim.stop()  # the bridge machine goes away
    read_until(again, lambda f: again.state == DeviceState.LOST, timeout=5)
    assert again.state == DeviceState.LOST


def test_a_backlog_larger_than_one_tty_read_comes_back_whole_at_the_device_pace(sims, devices):
    # A reader that stalled (its process paused) finds frames waiting: 40 at 500 Hz are 15 KB,
    # handed over by the tty 4 KB at a time, by a kernel worker. A read takes what the tty has
    # handed over (waiting a moment for the next 4 KB); on a busy host that worker comes later
    # and the rest is the next read's. Either way every frame comes back, in order, each
    # read's frames one device period apart (their device times, not when they were read).
    sim = sims(rate_hz=500.0)
    dev = devices(rate_hz=500.0, **sim.driver_config)
    dev.start()
    read_until(dev, lambda f: len(f) >= 5)
    previous_read_before = time.time_ns()
    n0 = sim.records_sent
    wait_until(lambda: sim.records_sent >= n0 + 40, 5, "40 frames waiting", poll=0.002)
    before = time.time_ns()
    reads = []
    while sum(map(len, reads)) < 40:
        reads.append(dev.read(0.5))
        assert reads[-1], f"frames missing after {sum(map(len, reads))}"
    for batch in reads:
        if len(batch) > 1:
            assert_spread_back([f.t_ns for f in batch], 2_000_000, before - previous_read_before)
    frames = [f for batch in reads for f in batch]
    assert (np.diff([f.seq for f in frames]) == 1).all()
    assert np.all(np.diff([f.t_ns for f in frames]) > 0)


def test_bridge_program_serves_a_backend_named_on_the_command_line():
    import signal
    import subprocess
    import sys

    cmd = [sys.executable, "-m", "acq_wire.tekscan_bridge", "--listen", "127.0.0.1:0",
           "--backend", "replay.sim_tekscan:SyntheticBackend", "--map", "grip.mp", "--sensitivity", "9"]
    proc = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    dev = None
    try:
        line = proc.stdout.readline()  # printed once it listens
        assert line.startswith("tekscan bridge: serving socket://127.0.0.1:"), proc.stderr.read()
        dev = TekscanGrip(port=line.split()[-1], rate_hz=500)
        dev.open()
        assert dev.info["map"] == "grip.mp" and dev.info["sensitivity"] == "9"
        dev.start()
        assert len(read_until(dev, lambda f: len(f) >= 100)) >= 100
        dev.close()
        proc.send_signal(signal.SIGINT)
        assert proc.wait(timeout=10) == 0
    finally:
        if dev is not None:
            dev.close()
        if proc.poll() is None:
            proc.kill()
            proc.wait()
        proc.stdout.close()
        proc.stderr.close()


def test_backend_specs_and_listen_addresses():
    from acq_wire.tekscan_bridge import load_backend, parse_listen

    assert isinstance(load_backend("replay.sim_tekscan:SyntheticBackend", sensors=2), SyntheticBackend)
    with pytest.raises(BridgeError, match="expected 'package.module:Class'"):
        load_backend("replay.sim_tekscan")
    with pytest.raises(BridgeError, match="No module named"):
        load_backend("nowhere.at_all:Backend")
    assert parse_listen("127.0.0.1:7450") == ("127.0.0.1", 7450)
    with pytest.raises(BridgeError, match="expected host:port"):
        parse_listen("localhost")


class FlakySDK(SyntheticBackend):
    """A backend whose capture fails now and then, and which cannot load calibrations."""

    def __init__(self, fail_every: int) -> None:
        super().__init__()
        self.fail_every = fail_every
        self.calls = 0

    def capture(self, t_s: float) -> bytes:
        self.calls += 1
        if self.calls % self.fail_every == 0:
            raise OSError("USB transfer failed")
        return super().capture(t_s)

    def load_calibration(self, path: str) -> None:
        raise RuntimeError("SDK error 17")


def test_sdk_failures_become_drops_and_error_replies(devices):
    pty = PtyLink()
    os.set_blocking(pty.master_fd, False)
    server = BridgeServer(SerialLink(pty=pty), FlakySDK(fail_every=10), period_us=2000).start()
    try:
        dev = devices(rate_hz=500, port=server.link.where)
        with pytest.raises(DeviceReplyError, match="backend failed: RuntimeError: SDK error 17"):
            dev.command("CAL grip.cal")
        dev.start()
        frames = read_until(dev, lambda f: f and f[-1].seq >= 49)
        assert [f.seq for f in frames if f.seq < 50] == [s for s in range(50) if (s + 1) % 10]
        assert dev.stats.dropped >= 5 and server.capture_errors >= 5
        assert "USB transfer failed" in server.last_capture_error
    finally:
        server.stop()


def test_simulator_refuses_rates_the_hardware_cannot_do():
    with pytest.raises(ValueError, match="period must be 1176..1000000 us, not 1000"):
        TekscanBridgeSimulator.open(rate_hz=1000)
