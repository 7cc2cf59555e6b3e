"""CyberGlove II: the real driver against the glove simulator over real pseudo-terminals,
and property tests of the record parser."""

from __future__ import annotations

import os
import time

import numpy as np
import pytest
import serial
from hypothesis import given, settings
from hypothesis import strategies as st

from acq_clients.devices import DeviceReplyError, DeviceState, DeviceTimeout
from acq_clients.devices.cyberglove import CyberGlove
from acq_common.errors import GloveConfigError
from acq_wire.cyberglove import (
    GloveParser,
    counters_rate,
    decode_timestamps,
    encode_timestamp,
    error_message,
    rate_counters,
    reply_error,
)
from acq_wire.pty import PtyLink
from replay.sim_cyberglove import CyberGloveSimulator
from tests.support.devices import assert_spread_back, drivers, read_until, simulators
from tests.support.zenoh_router import wait_until


@pytest.fixture
def sims():
    yield from simulators(CyberGloveSimulator, keep_send_times=True)


@pytest.fixture
def devices():
    yield from drivers(CyberGlove)


def collect(dev: CyberGlove, stream: str, n: int, timeout: float = 10.0) -> list:
    frames = read_until(dev, lambda fs: sum(f.stream == stream for f in fs) >= n, timeout)
    got = [f for f in frames if f.stream == stream]
    assert len(got) >= n, f"only {len(got)} {stream} frames within {timeout} s"
    return got


def expected(sim: CyberGloveSimulator, stream: str, n: int) -> np.ndarray:
    """What the simulator's source gave for the first ``n`` records it sent."""
    return np.concatenate([sim.source.block(stream, np.array([t])) for t in sim.sent_t[:n]])


def measured_rate(frames) -> float:
    t = np.array([f.t_ns for f in frames], dtype=np.float64)
    return (len(t) - 1) / ((t[-1] - t[0]) * 1e-9)


# -- driver against the simulator -------------------------------------------------
def test_streaming_22_sensors_values_and_rate(sims, devices):
    sim = sims()
    dev = devices(port=sim.driver_config["port"], rate_hz=150)
    dev.open()
    assert sim.rate_hz == pytest.approx(150.0)
    assert dev.streams == ["cyberglove/joints"]
    dev.start()
    frames = collect(dev, "cyberglove/joints", 150)
    dev.stop()
    values = np.stack([f.values for f in frames])
    assert values.shape == (len(frames), 22) and values.dtype == np.uint8
    np.testing.assert_array_equal(values, expected(sim, "cyberglove/joints", len(frames)))
    assert [f.seq for f in frames] == list(range(len(frames)))
    assert dev.stats.dropped == 0 and dev.stats.parse_errors == 0
    assert measured_rate(frames) == pytest.approx(150.0, rel=0.2)


def test_open_queries_go_into_info(sims, devices):
    sim = sims()
    dev = devices(port=sim.driver_config["port"])
    dev.open()
    assert dev.info["sensors"] == "22" and dev.info["max_sensors"] == "22"
    assert dev.info["connection_status"] == "0x03"
    assert "CyberGlove II" in dev.info["identity"]
    wanted = {b"?S", b"?N", b"?G", b"?i"}
    # each is logged just after its reply
    wait_until(lambda: wanted <= {c[:2] for c in sim.commands}, 5, "the commands logged", poll=0.002)


def test_18_sensor_glove_records_joints18(sims, devices):
    sim = sims(sensors=18)
    dev = devices(port=sim.driver_config["port"])
    dev.open()
    assert dev.streams == ["cyberglove/joints18"]
    dev.start()
    frames = collect(dev, "cyberglove/joints18", 20)
    np.testing.assert_array_equal(np.stack([f.values for f in frames]), expected(sim, "cyberglove/joints18", len(frames)))


def test_sensor_count_is_set_from_the_driver(sims, devices):
    sim = sims(sensors=22)
    dev = devices(port=sim.driver_config["port"], sensors=18)
    dev.open()
    assert sim.n_sensors == 18 and dev.streams == ["cyberglove/joints18"]


def test_status_byte_and_glove_timestamps(sims, devices):
    sim = sims()
    dev = devices(port=sim.driver_config["port"], status=True, timestamp=True)
    dev.open()
    assert dev.streams == ["cyberglove/joints", "cyberglove/status"]
    dev.start()
    joints = collect(dev, "cyberglove/joints", 30)
    statuses = [f for f in dev.read(0.5) if f.stream == "cyberglove/status"]  # keep reading: status follows joints
    np.testing.assert_array_equal(np.stack([f.values for f in joints]), expected(sim, "cyberglove/joints", len(joints)))
    assert sim.flags[b"U"] == 1 and sim.flags[b"D"] == 1
    assert dev.stats.frames["cyberglove/status"] >= 30
    assert all(int(f.values[0]) & 0x04 for f in statuses)  # light on (bit 2)
    assert dev.last_glove_time == pytest.approx(sim.sent_t[dev.stats.frames["cyberglove/joints"] - 1] * 1000, abs=2)


def test_poll_mode(sims, devices):
    sim = sims()
    dev = devices(port=sim.driver_config["port"], mode="poll", rate_hz=50)
    dev.open()
    dev.start()
    frames = collect(dev, "cyberglove/joints", 40)
    assert not sim.streaming
    np.testing.assert_array_equal(np.stack([f.values for f in frames]), expected(sim, "cyberglove/joints", len(frames)))
    assert measured_rate(frames) == pytest.approx(50.0, rel=0.2)


def streamed_then_stopped(sims, devices, n: int):
    """A simulator and its driver that streamed ``n`` records and was stopped."""
    sim = sims()
    dev = devices(port=sim.driver_config["port"])
    dev.open()
    dev.start()
    collect(dev, "cyberglove/joints", n)
    dev.stop()
    return sim, dev


def test_stop_then_start_again(sims, devices):
    sim, dev = streamed_then_stopped(sims, devices, 10)
    assert not sim.streaming
    dev.start()
    frames = collect(dev, "cyberglove/joints", 10)
    assert frames[0].seq == 0 and dev.stats.parse_errors == 0


def test_records_left_in_the_port_after_a_stop_are_not_the_next_streams_first(sims, devices):
    """Records a glove sent after the stop's drain had ended (a simulator held up on a busy host
    did, 11 of them) wait in the port: the next start must not number them as its first samples,
    whose read times would anchor the new stream's clock a second early."""
    sim, dev = streamed_then_stopped(sims, devices, 5)
    sim.send(record(bytes([7]) * 22) * 11)
    dev.start()
    frames = collect(dev, "cyberglove/joints", 5)
    assert frames[0].seq == 0 and not any((f.values == 7).all() for f in frames)

# -- error replies ---------------------------------------------------------------
def test_glove_not_plugged_in_at_open(sims, devices):
    sim = sims()
    sim.glove_connected = False
    dev = devices(port=sim.driver_config["port"])
    with pytest.raises(DeviceReplyError, match="glove not plugged in"):
        dev.open()


def test_bad_sensor_count_is_refused(sims, devices):
    sim = sims()
    dev = devices(port=sim.driver_config["port"], sensors=20)
    with pytest.raises(DeviceReplyError, match=r"number out of range \(en\)"):
        dev.open()


def test_too_fast_rate_is_refused(sims, devices):
    sim = sims()
    dev = devices(port=sim.driver_config["port"], rate_hz=400)
    with pytest.raises(DeviceReplyError, match=r"sampling too fast.*\(es\)"):
        dev.open()


def test_unknown_command(sims, devices):
    sim = sims()
    dev = devices(port=sim.driver_config["port"])
    dev.open()
    with pytest.raises(DeviceReplyError, match=r"unknown command \(e\?\)"):
        dev.command(b"Z", 0)
    assert dev.command(b"?N", 1) == bytes([22])  # still in step afterwards


def test_glove_unplugged_while_streaming(sims, devices):
    sim = sims()
    dev = devices(port=sim.driver_config["port"])
    dev.open()
    dev.start()
    collect(dev, "cyberglove/joints", 5)
    sim.glove_connected = False
    deadline = time.monotonic() + 5
    while dev.glove_errors == 0 and time.monotonic() < deadline:
        dev.read(0.1)
    assert dev.glove_errors > 0
    assert "glove not plugged in" in dev.stats.last_error
    assert dev.stats.parse_errors == 0


def test_silent_port_times_out():
    with PtyLink() as link:
        dev = CyberGlove(port=link.slave_path, reply_timeout=0.3)
        with pytest.raises(DeviceTimeout, match="no reply"):
            dev.open()


def test_ascii_rate_command(sims):
    sim = sims()
    with serial.serial_for_url(sim.driver_config["port"], baudrate=115200, timeout=1) as port:
        port.write(b"t 2560 1\r")
        assert port.read_until(b"\x00") == b"t 2560 1\r\x00"
    assert sim.rate_hz == pytest.approx(45.0)


def test_bad_options_are_refused_before_opening():
    with pytest.raises(GloveConfigError, match="mode"):
        CyberGlove(port="loop://", mode="burst")
    with pytest.raises(GloveConfigError, match="rate must be positive"):
        CyberGlove(port="loop://", rate_hz=0)


def test_rate_counter_mapping():
    assert rate_counters(100) == (1152, 1)
    assert rate_counters(45) == (2560, 1)
    c1, c2 = rate_counters(1.0)
    assert c2 > 1 and c1 <= 0xFFFF and counters_rate(c1, c2) == pytest.approx(1.0, rel=1e-3)
    with pytest.raises(ValueError):
        rate_counters(0)


# -- a port that disappears -----------------------------------------------------
def test_lost_port_then_reconnect(sims, devices, tmp_path):
    link = tmp_path / "ttyGLOVE"  # like a udev by-id symlink
    sim = sims()
    os.symlink(sim.driver_config["port"], link)
    dev = devices(port=str(link))
    dev.retry_interval_s = 0.1
    dev.open()
    dev.start()
    before = collect(dev, "cyberglove/joints", 10)
    sim.stop()  # the port vanishes mid-stream
    deadline = time.monotonic() + 5
    while dev.state != DeviceState.LOST and time.monotonic() < deadline:
        dev.read(0.1)
    assert dev.state == DeviceState.LOST
    assert "went away" in dev.stats.last_error
    assert dev.read(0.05) == []  # nothing to reopen yet: stays LOST
    assert dev.state == DeviceState.LOST
    sim2 = sims()
    tmp = tmp_path / "new"
    os.symlink(sim2.driver_config["port"], tmp)
    os.replace(tmp, link)
    frames = collect(dev, "cyberglove/joints", 10)
    assert dev.state == DeviceState.STREAMING and dev.stats.reconnects == 1
    assert frames[0].seq > before[-1].seq  # the record counter goes on across the outage
    np.testing.assert_array_equal(frames[-1].values, expected(sim2, "cyberglove/joints", len(frames))[-1])


# -- parser properties -------------------------------------------------------------
def record(values: bytes, header: bytes = b"S", status: int | None = None) -> bytes:
    return header + values + (bytes([status]) if status is not None else b"") + b"\x00"


sensor_rows = st.lists(st.binary(min_size=22, max_size=22).map(lambda b: bytes(max(1, min(254, x)) for x in b)),
                       min_size=1, max_size=12)


def decode_all(parser: GloveParser, data: bytes, chunks: list[int] | None = None) -> list[bytes]:
    out: list[bytes] = []
    pieces = [data]
    if chunks:
        pieces, pos = [], 0
        for c in chunks:
            pieces.append(data[pos : pos + c])
            pos += c
        pieces.append(data[pos:])
    for p in pieces:
        out += [r.tobytes() for r in parser.feed(p).sensors]
    return out


def is_subsequence(small: list, big: list) -> bool:
    it = iter(big)
    return all(any(x == y for y in it) for x in small)


@given(st.binary(max_size=2000))
def test_parser_survives_random_bytes(data):
    parser = GloveParser(22, status=True)
    rec = parser.feed(data)
    assert rec.sensors.shape[1] == 22 and len(rec.status) == len(rec)
    assert (rec.sensors != 0).all()


@given(sensor_rows, st.lists(st.binary(max_size=60), min_size=1, max_size=12))
def test_valid_records_around_garbage_are_decoded(rows, garbage):
    stream = b"".join(g + record(r) for r, g in zip(rows, garbage * len(rows)))
    parser = GloveParser(22)
    got = decode_all(parser, stream)
    assert is_subsequence(rows, got)


@given(sensor_rows, st.lists(st.integers(1, 50), max_size=20))
def test_chunking_does_not_matter(rows, chunks):
    stream = b"".join(record(r) for r in rows)
    assert decode_all(GloveParser(22), stream, chunks) == rows


@given(sensor_rows, st.integers(0, 11), st.integers(1, 22))
def test_truncated_record_is_counted_and_neighbours_survive(rows, which, cut):
    which %= len(rows)
    recs = [record(r) for r in rows]
    recs[which] = recs[which][: len(recs[which]) - cut]  # loses its NUL and maybe sensor bytes
    parser = GloveParser(22)
    got = decode_all(parser, b"".join(recs))
    assert got == rows[:which] + rows[which + 1 :]
    assert parser.errors == (1 if which < len(rows) - 1 else 0)  # the last one is still waiting


@given(sensor_rows, st.integers(0, 11), st.integers(1, 22))
def test_zero_inside_a_record_breaks_only_that_record(rows, which, pos):
    which %= len(rows)
    recs = [record(r) for r in rows]
    broken = bytearray(recs[which])
    broken[pos] = 0
    recs[which] = bytes(broken)
    parser = GloveParser(22)
    got = decode_all(parser, b"".join(recs))
    assert got == rows[:which] + rows[which + 1 :]
    assert parser.errors >= 1


def test_error_records_and_counts():
    parser = GloveParser(22)
    good = bytes(range(1, 23))
    rec = parser.feed(b"junk\x00" + record(good) + b"Seg\x00" + b"S" + good + b"ey\x00")
    assert [r.tobytes() for r in rec.sensors] == [good]
    assert rec.errors == [b"g", b"y"] and parser.errors == 1


def test_status_and_timestamp_layout():
    parser = GloveParser(18, status=True, timestamp=True)
    vals = bytes(range(10, 28))
    data = b"G" + vals + encode_timestamp(123456789) + bytes([0x05]) + b"\x00"
    rec = parser.feed(data)
    assert rec.sensors[0].tobytes() == vals and rec.status.tolist() == [5]
    assert rec.timestamps.tolist() == [123456789]
    assert 0 not in encode_timestamp(0)
    assert decode_timestamps(np.frombuffer(encode_timestamp(2**34), np.uint8)[None]).tolist() == [2**34]


@settings(max_examples=50)
@given(st.binary(min_size=1, max_size=300))
def test_runaway_garbage_without_nul_is_dropped(data):
    parser = GloveParser(22)
    parser.feed(data.replace(b"\x00", b"\x01") * 2)
    assert len(parser._pieces.tail) <= 4 * parser.record_len


def test_records_read_together_are_back_dated_one_period_apart(sims, devices):
    sim = sims()
    dev = devices(port=sim.driver_config["port"], rate_hz=100)
    dev.open()
    assert dev.info["glove_rate_hz"] == "100"
    dev.start()
    collect(dev, "cyberglove/joints", 3)
    previous_read_before = time.time_ns()
    n0 = sim.records_sent
    wait_until(lambda: sim.records_sent >= n0 + 10, 5, "10 records waiting", poll=0.002)  # they wait in the port
    before = time.time_ns()
    batch = dev.read(0.5)
    t = np.array([f.t_ns for f in batch])
    assert len(t) >= 8
    assert_spread_back(t, 10_000_000, before - previous_read_before)
    assert t[-1] <= min(f.t_read_ns for f in batch)  # taken before it was read
    assert all(before <= f.t_read_ns <= time.time_ns() for f in batch)


@given(sensor_rows, st.integers(0, 11), st.sampled_from([b"X", b"\x01", b"s"]))
def test_corrupted_header_loses_only_that_record(rows, which, header):
    which %= len(rows)
    recs = [record(r) for r in rows]
    recs[which] = header + recs[which][1:]
    parser = GloveParser(22)
    got = decode_all(parser, b"".join(recs))
    assert got == rows[:which] + rows[which + 1 :]
    assert parser.errors == 1


@pytest.mark.parametrize("junk", [b"\x00noise\x00", b"noise without nul", b"S\x05\x06\x00", b"\xff" * 200 + b"\x00"])
def test_line_noise_mid_stream_is_counted_and_nothing_valid_is_lost(sims, devices, junk):
    sim = sims()
    dev = devices(port=sim.driver_config["port"])
    dev.open()
    dev.start()
    collect(dev, "cyberglove/joints", 5)
    sim.inject(junk)
    deadline = time.monotonic() + 5
    frames = []
    while dev.stats.parse_errors == 0 and time.monotonic() < deadline:
        frames += dev.read(0.1)
    frames += collect(dev, "cyberglove/joints", 10)
    assert dev.stats.parse_errors >= 1 and dev.state == DeviceState.STREAMING
    # the glove numbers nothing: a lost record would shift the driver's count against the values
    last = [f for f in frames if f.stream == "cyberglove/joints"][-1]
    np.testing.assert_array_equal(last.values, expected(sim, "cyberglove/joints", last.seq + 1)[-1])


def test_silent_glove_is_lost_then_found_again(sims, devices):
    sim = sims()
    dev = devices(port=sim.driver_config["port"], silence_timeout=0.3)
    dev.retry_interval_s = 0.1
    dev.open()
    dev.start()
    collect(dev, "cyberglove/joints", 5)
    sim.stop_streaming()  # the port stays open, but nothing comes any more (glove off, out of range)
    deadline = time.monotonic() + 5
    while dev.state != DeviceState.LOST and time.monotonic() < deadline:
        dev.read(0.1)
    assert dev.state == DeviceState.LOST and "no data for" in dev.stats.last_error
    collect(dev, "cyberglove/joints", 5)  # it answers again: reopened and streaming
    assert dev.stats.reconnects == 1 and sim.streaming


def test_a_reader_the_host_did_not_run_is_no_silent_glove(sims, devices):
    # A busy host runs neither the reading thread nor (here) the device's side for a while: the
    # first wait after it hears nothing yet. That is not the glove being silent for so long;
    # the silence is the time the driver listened (a reading thread judged it on the host's clock).
    sim = sims()
    dev = devices(port=sim.driver_config["port"], silence_timeout=0.3)
    dev.open()
    dev.start()
    collect(dev, "cyberglove/joints", 5)
    sim.stop_streaming()  # the device's side is held up too: nothing waits in the port
    while dev.read(0.05):  # what was on its way
        pass
    time.sleep(1.0)  # the reading thread does not run for over three silence timeouts
    assert dev.read(0.05) == [] and dev.state == DeviceState.STREAMING
    sim.start_streaming()
    collect(dev, "cyberglove/joints", 5)
    assert dev.state == DeviceState.STREAMING and dev.stats.reconnects == 0


@pytest.mark.parametrize("code,text", [(b"?", "unknown command"), (b"n", "number out of range"),
                                       (b"y", "sync too fast"), (b"g", "glove not plugged in"),
                                       (b"s", "sampling too fast")])
def test_every_error_code_has_a_clear_message(code, text):
    assert reply_error(b"e" + code + b"\x00", b"N\x05") == code
    assert reply_error(b"N\x05e" + code + b"\x00", b"N\x05") == code  # after the echo
    assert text in error_message(code) and f"(e{code.decode()})" in error_message(code)
    assert reply_error(b"N\x05\x00", b"N\x05") is None


class LossyGlove(CyberGloveSimulator):
    """A glove whose records 300-524 (1.5 s, 2 s in) are lost on the radio link: built, their
    timestamps counted, never sent, while the glove's clock goes on."""

    lost = range(300, 525)

    def next_record(self, t_s: float) -> bytes:
        record = super().next_record(t_s)
        return b"" if self._k in self.lost else record


@pytest.fixture
def lossy_sims():
    yield from simulators(LossyGlove, keep_truth=True)


def test_glove_timestamps_number_the_records_so_a_lost_one_leaves_a_gap(lossy_sims, devices):
    sim = lossy_sims()
    dev = devices(port=sim.driver_config["port"], rate_hz=150, timestamp=True)
    dev.open()
    dev.start()
    frames = read_until(dev, lambda fs: any(f.seq > 300 + 225 + 150 for f in fs), 15)
    dev.stop()
    seqs = np.array([f.seq for f in frames])
    assert (np.diff(seqs) >= 1).all()
    gaps = np.flatnonzero(np.diff(seqs) > 1)
    assert [(seqs[g], seqs[g + 1]) for g in gaps] == [(299, 525)]  # the gap the glove's clock went on through
    assert dev.stats.dropped == 225
    assert dev.describe()["seq_source"] == "device"  # so the files count the gap as lost samples
    truth = dict(sim.truth)
    err = np.array([f.t_ns - truth[f.seq] for f in frames])
    assert np.abs(err - np.median(err)).max() < 5_000_000  # without timestamps: 1.5 s off
