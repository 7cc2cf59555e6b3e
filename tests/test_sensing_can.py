"""The sensing can driver against its simulator through a real pseudo-terminal."""

from __future__ import annotations

import os
import time

import numpy as np
import pytest
from hypothesis import given
from hypothesis import strategies as st
from hypothesis.extra import numpy as hnp

from acq_clients.devices import DeviceError, DeviceOpenError, DeviceReplyError, DeviceState, driver_class
from acq_clients.devices.sensing_can import SensingCan
from acq_synthetic.signals import SignalSource, sample_times
from acq_wire.framing import FrameDecoder
from acq_wire.sensing_can import SENSING_CAN_FORMAT, pack_sample, unpack_samples
from replay.sim_sensing_can import SensingCanSimulator
from replay.sim_tekscan import BLOCK
from replay.simulators import open_simulator
from tests.support.devices import drivers, read_until, simulators

TAXELS, ACCEL = "sensing_can/taxels", "sensing_can/accel"


@pytest.fixture
def sims():
    yield from simulators(SensingCanSimulator)


@pytest.fixture
def devices():
    yield from drivers(SensingCan, opened=True)


def of(frames, name):
    return [f for f in frames if f.stream == name]


def expected(source: SignalSource, name: str, rate_hz: float, seqs: list[int]) -> np.ndarray:
    blocks: dict[int, np.ndarray] = {}
    out = []
    for s in seqs:
        start = s - s % BLOCK
        if start not in blocks:
            blocks[start] = source.block(name, sample_times(rate_hz, start, BLOCK))
        out.append(blocks[start][s - start])
    return np.stack(out)


@given(
    taxels=hnp.arrays(np.uint8, (10, 4)),
    accel=hnp.arrays(np.uint16, (10, 3), elements=st.integers(0, 1023)),
)
def test_payload_packs_and_unpacks(taxels, accel):
    payload = pack_sample(taxels, accel)
    assert len(payload) == 80
    tx, ac, ok = unpack_samples(payload * 2)
    assert ok.tolist() == [True, True]
    np.testing.assert_array_equal(tx[1], taxels)
    np.testing.assert_array_equal(ac[0], accel)


@pytest.mark.parametrize("rate_hz", [100.0, 40.0])
def test_values_equal_the_source_at_rate(sims, devices, rate_hz):
    sim = sims(rate_hz=rate_hz, source=SignalSource("sensing_can", seed=5))
    dev = devices(rate_hz=rate_hz, **sim.driver_config)
    assert sim.rate_hz == rate_hz  # the driver's RATE command set it
    dev.start()
    n = int(rate_hz * 1.2)
    t0 = time.monotonic()
    frames = read_until(dev, lambda f: len(f) >= 2 * n)
    wall = time.monotonic() - t0
    dev.stop()
    taxels, accel = of(frames, TAXELS), of(frames, ACCEL)
    assert len(taxels) == len(accel) >= n
    seqs = [f.seq for f in taxels]
    assert seqs == list(range(len(taxels))) == [f.seq for f in accel]
    assert [f.t_ns for f in taxels] == [f.t_ns for f in accel]
    source = SignalSource("sensing_can", seed=5)
    got_t = np.stack([f.values for f in taxels])
    got_a = np.stack([f.values for f in accel])
    assert got_t.shape == (len(seqs), 10, 4) and got_t.dtype == np.uint8
    assert got_a.shape == (len(seqs), 10, 3) and got_a.dtype == np.uint16
    np.testing.assert_array_equal(got_t, expected(source, TAXELS, rate_hz, seqs))
    np.testing.assert_array_equal(got_a, expected(source, ACCEL, rate_hz, seqs))
    assert dev.stats.dropped == 0 and dev.stats.parse_errors == 0
    assert len(taxels) / wall == pytest.approx(rate_hz, rel=0.15)


def test_identity(sims, devices):
    sim = sims()
    dev = devices(**sim.driver_config)
    assert dev.info["device"] == "sensing_can" and dev.info["serial"] == "SIM-CAN-0001"
    assert dev.info["panels"] == "10" and dev.info["elements"] == "4" and dev.info["rate_hz"] == "100"
    assert sim.commands[:3] == ["STOP", "ID", "RATE 100"]


def test_commands_and_bad_commands(sims, devices):
    sim = sims()
    dev = devices(**sim.driver_config)
    assert dev.command("RATE 50") == "50"
    for line, message in [
        ("FROB", "unknown command"),
        ("RATE 500", "bad value: rate must be 1..100 Hz, got '500'"),
        ("RATE", "bad value"),
        ("RATE x", "bad value"),
        ("START now", "no arguments expected"),
    ]:
        with pytest.raises(DeviceReplyError, match=message):
            dev.command(line)
    with pytest.raises(DeviceError, match="one line of ASCII"):
        dev.command("RATE 5\nSTART")
    assert sim.rate_hz == 50 and not sim.streaming
    assert FrameDecoder(SENSING_CAN_FORMAT).feed(sim.answer(None))[0].text == "? line too long"


def test_a_skipped_sample_counts_as_one_drop(sims, devices):
    sim = sims(skip_seqs=(3, 10, 11))
    dev = devices(**sim.driver_config)
    dev.start()
    frames = of(read_until(dev, lambda f: f and f[-1].seq >= 15), TAXELS)
    seqs = [f.seq for f in frames]
    assert seqs[:5] == [0, 1, 2, 4, 5] and 10 not in seqs and 11 not in seqs
    assert dev.stats.dropped == 3


def test_garbage_and_bad_samples_are_counted_and_others_survive(sims, devices):
    sim = sims()
    dev = devices(**sim.driver_config)
    dev.start()
    read_until(dev, lambda f: len(f) >= 4)
    sim.inject(b"\xa5\x43\x44garbage")  # a sync word and a plausible start, then nonsense
    read_until(dev, lambda f: dev.stats.parse_errors >= 1 and len(f) >= 4)  # seen, apart from what follows
    reserved = bytearray(pack_sample(np.zeros((10, 4)), np.zeros((10, 3))))
    reserved[-1] = 0x80  # reserved accelerometer bits set: framed correctly, but not a valid sample
    sim.inject(SENSING_CAN_FORMAT.encode_data(9999, bytes(reserved)))
    frames = read_until(dev, lambda f: len(f) >= 10)
    assert dev.stats.parse_errors == 1 and dev.stats.rejected == {"value_range": 1}
    assert "reserved accelerometer bits" in dev.stats.last_error
    assert dev.stats.dropped == 0
    seqs = [f.seq for f in of(frames, TAXELS)]
    assert seqs == list(range(seqs[0], seqs[0] + len(seqs)))


def test_disappearing_port_goes_lost_then_reconnects(sims, devices, tmp_path):
    link = tmp_path / "rfcomm0"
    first = sims()
    os.symlink(first.link.where, link)
    dev = devices(port=str(link))
    dev.retry_interval_s = 0.05
    dev.start()
    before = read_until(dev, lambda f: len(f) >= 10)
    first.stop()
    read_until(dev, lambda f: dev.state == DeviceState.LOST, timeout=5)
    assert dev.state == DeviceState.LOST and "port gone" in dev.stats.last_error
    second = sims()
    tmp = tmp_path / "next"
    os.symlink(second.link.where, tmp)
    os.replace(tmp, link)
    after = read_until(dev, lambda f: len(f) >= 10)
    assert dev.state == DeviceState.STREAMING and dev.stats.reconnects == 1
    seqs = [f.seq for f in of(before + after, TAXELS)]
    assert seqs == sorted(set(seqs))


def test_wrong_port_and_bad_rate():
    with pytest.raises(DeviceOpenError, match="does not answer like a sensing_can"):
        SensingCan(port="loop://", reply_timeout=0.3).open()
    with pytest.raises(DeviceOpenError, match="cannot open port"):
        SensingCan(port="/nonexistent/rfcomm9").open()
    with pytest.raises(DeviceOpenError, match="rate 250"):
        SensingCan(port="loop://", rate_hz=250)


def test_tables_find_these_classes():
    sim = open_simulator("sensing_can", rate_hz=100, keep_send_times=True)
    try:
        assert isinstance(sim, SensingCanSimulator) and set(sim.driver_config) == {"port"}
    finally:
        sim.stop()
    assert driver_class("sensing_can") is SensingCan


def test_replays_a_recording_at_its_own_timing(sims, devices):
    from formats.meta import Header
    from formats.recording import Recording, StreamData
    from replay.recorded import RecordedSource

    n = 60
    t_s = np.cumsum(np.random.default_rng(1).uniform(0.005, 0.015, n))  # jittery, about 100 Hz
    t_ns = 1_700_000_000_000_000_000 + np.rint(t_s * 1e9).astype(np.int64)
    synth = SignalSource("sensing_can", seed=9)
    streams = {name: StreamData(name, t_ns, np.arange(n), synth.block(name, t_s)) for name in (TAXELS, ACCEL)}
    rec = Recording("can.mcap", "mcap", Header(device="sensing_can", streams=list(streams)), streams=streams)
    source = RecordedSource(rec)
    sim = sims(source=source, schedule=source.schedule)
    dev = devices(**sim.driver_config)
    dev.start()
    frames = read_until(dev, lambda f: len(f) >= 2 * n)
    np.testing.assert_array_equal(np.stack([f.values for f in of(frames, TAXELS)]), streams[TAXELS].values)
    np.testing.assert_array_equal(np.stack([f.values for f in of(frames, ACCEL)]), streams[ACCEL].values)
    assert read_until(dev, lambda f: not sim.streaming, timeout=2) == []  # the schedule ran out, nothing more


def test_a_stream_left_running_by_a_crashed_client_is_stopped_on_open(sims, devices):
    sim = sims()
    crashed = devices(**sim.driver_config)
    crashed.start()
    read_until(crashed, lambda f: len(f) >= 4)
    crashed._close()  # gone without STOP: the can keeps streaming into the port
    assert sim.streaming
    answer = sim.answer
    cut = SENSING_CAN_FORMAT.encode_data(1, bytes(80))[:30]  # the new client opens mid-frame
    pending = [cut]
    sim.answer = lambda line: (pending.pop() if line == "STOP" and pending else b"") + answer(line)
    dev = devices(**sim.driver_config)
    assert not sim.streaming and dev.info["serial"] == "SIM-CAN-0001"
    assert dev.decoder.skipped_bytes >= 30  # the cut frame was there, but is not this session's error
    dev.start()
    frames = of(read_until(dev, lambda f: len(f) >= 20), TAXELS)
    assert [f.seq for f in frames] == list(range(len(frames)))
    assert dev.stats.parse_errors == 0 and dev.stats.dropped == 0


def test_simulator_refuses_rates_the_can_cannot_do():
    with pytest.raises(ValueError, match="rate must be 1..100 Hz, not 500"):
        SensingCanSimulator.open(rate_hz=500)
