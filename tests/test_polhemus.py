"""Polhemus Liberty: the real driver against the tracker simulator over real
pseudo-terminals, and property tests of the binary and ASCII parsers."""

from __future__ import annotations

import os
import time

import numpy as np
import pytest
import serial
from hypothesis import example, given, settings
from hypothesis import strategies as st

from acq_clients.devices import DeviceOpenError, DeviceReplyError, DeviceState, DeviceTimeout
from acq_clients.devices.polhemus import Liberty
from acq_common.errors import HandleError, LibertyConfigError
from acq_wire.polhemus import (
    HEADER,
    NO_ERROR,
    SYNC,
    AsciiParser,
    BinaryParser,
    euler_to_quat,
    normalise_output,
    quat_to_euler,
    record_dtype,
)
from acq_wire.pty import PtyLink
from replay.sim_polhemus import LibertySimulator
from tests.support.devices import assert_spread_back, drivers, read_until, simulators
from tests.support.zenoh_router import wait_until


@pytest.fixture
def sims():
    yield from simulators(LibertySimulator, keep_send_times=True)


@pytest.fixture
def devices():
    yield from drivers(Liberty)


def collect(dev: Liberty, n: int, timeout: float = 10.0) -> tuple[list, list]:
    frames = read_until(dev, lambda fs: sum(f.stream == "polhemus/counters" for f in fs) >= n, timeout)
    poses = [f for f in frames if f.stream == "polhemus/pose"]
    counters = [f for f in frames if f.stream == "polhemus/counters"]
    assert len(counters) >= n, f"only {len(counters)} frames within {timeout} s"
    return poses, counters


def source_poses(sim: LibertySimulator, counters: list, station_index: np.ndarray) -> np.ndarray:
    """The source's poses for the frames the driver got (by the device frame count)."""
    first = int(station_index[0])
    rows = []
    for c in counters:
        t = sim.sent_t[int(c.values[first, 1])]
        rows.append(sim.source.block("polhemus/pose", np.array([t])).reshape(8, 7))
    return np.stack(rows)


def same_rotation(a: np.ndarray, b: np.ndarray, atol: float) -> None:
    sign = np.sign(np.sum(a * b, axis=-1, keepdims=True))
    np.testing.assert_allclose(a * sign, b, atol=atol)


def measured_rate(frames) -> float:
    t = np.array([f.t_ns for f in frames], dtype=np.float64)
    return (len(t) - 1) / ((t[-1] - t[0]) * 1e-9)


# -- driver against the simulator ---------------------------------------------------
def test_binary_continuous_values_rate_and_inactive_stations(sims, devices):
    sim = sims(stations=(1, 3, 4))
    dev = devices(port=sim.driver_config["port"])
    dev.open()
    assert dev.active == (1, 3, 4) and dev.info["active_stations"] == "1,3,4"
    assert dev.info["format"] == "binary" and "Liberty" in dev.info["model"]
    dev.start()
    poses, counters = collect(dev, 240)
    dev.stop()
    idx = np.array([0, 2, 3])
    got = np.stack([f.values for f in poses])
    want = source_poses(sim, counters, idx)
    np.testing.assert_array_equal(got[:, idx], want[:, idx].astype(np.float32))  # binary float32: exact
    assert np.isnan(got[:, [1, 4, 5, 6, 7]]).all()
    fc = np.stack([c.values for c in counters])[:, idx, 1]
    assert (fc == fc[:, :1]).all()  # all stations of one frame carry the same count
    assert [f.seq for f in counters] == fc[:, 0].tolist()
    assert np.all(np.diff(fc[:, 0]) == 1)
    assert dev.stats.dropped == 0 and dev.stats.parse_errors == 0
    assert measured_rate(counters) == pytest.approx(240.0, rel=0.2)


def test_binary_euler_output_gives_quaternions(sims, devices):
    sim = sims(stations=(1, 8))
    dev = devices(port=sim.driver_config["port"], output=(2, 4, 9))
    dev.open()
    dev.start()
    poses, counters = collect(dev, 30)
    idx = np.array([0, 7])
    got = np.stack([f.values for f in poses])[:, idx].astype(np.float64)
    want = source_poses(sim, counters, idx)[:, idx].astype(np.float64)
    np.testing.assert_allclose(got[..., :3], want[..., :3], rtol=1e-6)
    same_rotation(got[..., 3:], want[..., 3:], atol=1e-5)  # float32 Euler angles on the wire
    assert dev.stats.parse_errors == 0


def test_ascii_euler_output_gives_quaternions(sims, devices):
    sim = sims(stations=(2, 5))
    dev = devices(port=sim.driver_config["port"], binary=False, output=(2, 4, 8, 9))
    dev.open()
    assert dev.info["format"] == "ascii" and sim.items == (2, 4, 8, 9, 1)
    dev.start()
    poses, counters = collect(dev, 50)
    idx = np.array([1, 4])
    got = np.stack([f.values for f in poses])[:, idx].astype(np.float64)
    want = source_poses(sim, counters, idx)[:, idx].astype(np.float64)
    np.testing.assert_allclose(got[..., :3], want[..., :3], atol=1e-3)  # ASCII: 3 decimals
    same_rotation(got[..., 3:], want[..., 3:], atol=1e-4)
    assert dev.stats.parse_errors == 0


def test_quaternion_output_in_ascii(sims, devices):
    sim = sims(stations=(1,))
    dev = devices(port=sim.driver_config["port"], binary=False, output=(2, 7, 9))
    dev.open()
    dev.start()
    poses, counters = collect(dev, 20)
    got = np.stack([f.values for f in poses])[:, 0].astype(np.float64)
    want = source_poses(sim, counters, np.array([0]))[:, 0]
    np.testing.assert_allclose(got, want, atol=1e-3)
    assert np.stack([c.values for c in counters])[:, 0, 0].tolist() == [0] * len(counters)  # no timestamp item


def test_inches_are_converted_to_cm(sims, devices):
    sim = sims(stations=(1,))
    dev = devices(port=sim.driver_config["port"], units="in")
    dev.open()
    assert not sim.cm
    dev.start()
    poses, counters = collect(dev, 20)
    got = np.stack([f.values for f in poses])[:, 0, :3]
    want = source_poses(sim, counters, np.array([0]))[:, 0, :3]
    np.testing.assert_allclose(got, want, rtol=1e-5)


def test_hemisphere_flips_positions(sims, devices):
    sim = sims(stations=(1, 2))
    dev = devices(port=sim.driver_config["port"], hemisphere=(-1, 0, 0))
    dev.open()
    np.testing.assert_array_equal(sim.hemisphere[:, 0], -1.0)
    dev.start()
    poses, counters = collect(dev, 20)
    got = np.stack([f.values for f in poses])[:, :2, :3]
    want = source_poses(sim, counters, np.array([0, 1]))[:, :2, :3]
    np.testing.assert_array_equal(got, -want)
    assert (got[..., 0] < 0).all()


def test_single_mode_polls_with_p(sims, devices):
    sim = sims(stations=(1, 2))
    dev = devices(port=sim.driver_config["port"], mode="single", rate_hz=30)
    dev.open()
    dev.start()
    poses, counters = collect(dev, 30)
    assert not sim.streaming
    assert [f.seq for f in counters] == list(range(len(counters)))
    got = np.stack([f.values for f in poses])[:, :2]
    np.testing.assert_array_equal(got, source_poses(sim, counters, np.array([0, 1]))[:, :2])
    assert measured_rate(counters) == pytest.approx(30.0, rel=0.2)


def test_stations_are_activated_by_the_driver(sims, devices):
    sim = sims(stations=(1, 2, 3, 4))
    dev = devices(port=sim.driver_config["port"], stations=(2, 4))
    dev.open()
    assert dev.active == (2, 4) and sim.active == {2, 4}
    dev.start()
    poses, _ = collect(dev, 10)
    got = np.stack([f.values for f in poses])
    assert not np.isnan(got[:, [1, 3]]).any() and np.isnan(got[:, [0, 2, 4, 5, 6, 7]]).all()


def test_frame_drops_are_counted_from_the_frame_count(sims, devices):
    sim = sims(stations=(1,))
    dev = devices(port=sim.driver_config["port"])
    dev.open()
    dev.start()
    collect(dev, 5)
    built, lost = sim.next_record, [7]

    def next_record(t_s: float) -> bytes:  # the tracker produced 7 frames the link lost, in their time
        out = built(t_s)
        if lost[0]:
            lost[0] -= 1
            return b""
        return out

    sim.next_record = next_record
    deadline = time.monotonic() + 5
    while dev.stats.dropped == 0 and time.monotonic() < deadline:
        dev.read(0.1)
    assert dev.stats.dropped == 7



def test_frames_left_in_the_port_after_a_stop_are_not_the_next_streams_first(sims, devices):
    """Frames the tracker sent after the stop's drain had ended wait in the port: the next start
    reads from its own first frame on (the stale ones' counts and read times are another stream's)."""
    sim = sims(stations=(1,))
    dev = devices(port=sim.driver_config["port"])
    dev.open()
    dev.start()
    collect(dev, 5)
    dev.stop()
    sim.send(b"".join(sim.frame_bytes(0.0, ord("C")) for _ in range(11)))
    fresh = sim.frame_count  # the next frame's count
    dev.start()
    _, counters = collect(dev, 5)
    assert counters[0].values[0, 1] >= fresh

@pytest.mark.parametrize("stations,waiting", [((1, 2), 10), (tuple(range(1, 9)), 40)], ids=["few", "backlog"])
def test_frames_read_together_are_back_dated_one_period_apart(sims, devices, stations, waiting):
    # "backlog": 40 frames of 8 stations are 15 KB, more than a tty hands over in one read
    # (4 KB): as after a stall of the client, they must still come back, and be spread, as one
    sim = sims(stations=stations)
    dev = devices(port=sim.driver_config["port"])
    dev.open()
    dev.start()
    collect(dev, 3)
    previous_read_before = time.time_ns()
    n0 = sim.records_sent
    wait_until(lambda: sim.records_sent >= n0 + waiting, 5, f"{waiting} frames waiting", poll=0.002)
    before = time.time_ns()
    batch = [f for f in dev.read(0.5) if f.stream == "polhemus/counters"]
    t = np.array([f.t_ns for f in batch])
    assert len(t) >= waiting - 2
    assert_spread_back(t, int(1e9 / 240), before - previous_read_before)
    assert (np.diff([f.seq for f in batch]) == 1).all()


@pytest.mark.parametrize("binary,junk", [(True, b"\x00\x01noise"), (True, b"LY\x01C \x00\xff\xff"),
                                         (False, b"garbage line\r\n"), (False, b"01  1.0 2.0")])
def test_line_noise_mid_stream_is_counted_and_nothing_valid_is_lost(sims, devices, binary, junk):
    sim = sims(stations=(1, 2))
    dev = devices(port=sim.driver_config["port"], binary=binary)
    dev.open()
    dev.start()
    collect(dev, 5)
    sim.inject(junk)
    deadline = time.monotonic() + 5
    while dev.stats.parse_errors == 0 and time.monotonic() < deadline:
        dev.read(0.1)
    poses, counters = collect(dev, 10)
    assert dev.stats.parse_errors >= 1 and dev.state == DeviceState.STREAMING
    assert dev.stats.dropped == 0  # the frame count shows no frame was lost
    got = np.stack([f.values for f in poses])[:, :2]
    want = source_poses(sim, counters, np.array([0, 1]))[:, :2]
    np.testing.assert_allclose(got, want, atol=0 if binary else 1e-3)


# -- error replies -----------------------------------------------------------------
def test_unplugged_station_is_refused(sims, devices):
    sim = sims(stations=(1,))
    dev = devices(port=sim.driver_config["port"], stations=(1, 6))
    with pytest.raises(DeviceReplyError, match=r"no sensor on station 6"):
        dev.open()


def test_no_active_station(sims, devices):
    sim = sims(stations=(1,))
    dev = devices(port=sim.driver_config["port"], stations=())
    with pytest.raises(DeviceOpenError, match="no active stations"):
        dev.open()


@pytest.mark.parametrize("command,why", [(b"Z\r", "invalid command"), (b"O*,2,99\r", "invalid parameter"),
                                         (b"F7\r", "invalid parameter"), (b"H1,0,0,0\r", "invalid parameter")])
def test_simulator_error_replies(sims, command, why):
    sim = sims()
    with serial.serial_for_url(sim.driver_config["port"], baudrate=115200, timeout=1) as port:
        port.write(command)
        line = port.read_until(b"\r\n")
    assert line.startswith(b"00" + command[:1] + b"E") and why.encode() in line


def test_error_reply_during_setup_is_raised(sims, devices):
    sim = sims()
    dev = devices(port=sim.driver_config["port"])
    dev.open()
    dev._write(b"O*,2,77\r")  # something the tracker refuses
    dev._write(b"\x16\r")
    with pytest.raises(DeviceReplyError, match=r"\*ERROR\* invalid parameter"):
        dev._await_reply(b"\x16")


def test_bad_options_are_refused_before_opening():
    with pytest.raises(ValueError, match="output item 6"):
        Liberty(port="loop://", output=(2, 6))
    with pytest.raises(ValueError, match="position item"):
        Liberty(port="loop://", output=(7, 9))
    with pytest.raises(LibertyConfigError, match="units"):
        Liberty(port="loop://", units="mm")
    with pytest.raises(LibertyConfigError, match="stations"):
        Liberty(port="loop://", stations=(0, 9))
    assert issubclass(LibertyConfigError, HandleError)


def test_silent_port_times_out():
    with PtyLink() as link:
        dev = Liberty(port=link.slave_path, reply_timeout=0.3)
        with pytest.raises(DeviceTimeout, match="no reply"):
            dev.open()


# -- a port that disappears ---------------------------------------------------------
def test_lost_port_then_reconnect(sims, devices, tmp_path):
    link = tmp_path / "ttyLIBERTY"
    sim = sims(stations=(1, 2))
    os.symlink(sim.driver_config["port"], link)
    dev = devices(port=str(link))
    dev.retry_interval_s = 0.1
    dev.open()
    dev.start()
    collect(dev, 10)
    sim.stop()
    deadline = time.monotonic() + 5
    while dev.state != DeviceState.LOST and time.monotonic() < deadline:
        dev.read(0.1)
    assert dev.state == DeviceState.LOST and "went away" in dev.stats.last_error
    sim2 = sims(stations=(1, 2))
    tmp = tmp_path / "new"
    os.symlink(sim2.driver_config["port"], tmp)
    os.replace(tmp, link)
    poses, counters = collect(dev, 10)
    assert dev.state == DeviceState.STREAMING and dev.stats.reconnects == 1
    np.testing.assert_array_equal(poses[-1].values[:2], source_poses(sim2, counters[-1:], np.array([0]))[0, :2])


def test_silent_tracker_is_lost_then_found_again(sims, devices):
    sim = sims(stations=(1,))
    dev = devices(port=sim.driver_config["port"], silence_timeout=0.3)
    dev.retry_interval_s = 0.1
    dev.open()
    dev.start()
    collect(dev, 5)
    sim.stop_streaming()  # nothing comes any more, the port stays
    deadline = time.monotonic() + 5
    while dev.state != DeviceState.LOST and time.monotonic() < deadline:
        dev.read(0.1)
    assert dev.state == DeviceState.LOST and "no data for" in dev.stats.last_error
    collect(dev, 5)
    assert dev.stats.reconnects == 1 and sim.streaming


# -- conversions ----------------------------------------------------------------------
@given(st.lists(st.floats(-179, 179), min_size=3, max_size=3).filter(lambda e: abs(e[1]) < 89))
def test_euler_quaternion_round_trip(euler):
    e = np.array(euler)
    q = euler_to_quat(e)
    assert np.linalg.norm(q) == pytest.approx(1.0)
    np.testing.assert_allclose(quat_to_euler(q), e, atol=1e-6)


def test_euler_convention():
    np.testing.assert_allclose(euler_to_quat([90, 0, 0]), [np.cos(np.pi / 4), 0, 0, np.sin(np.pi / 4)])
    np.testing.assert_allclose(euler_to_quat([0, 0, 90]), [np.cos(np.pi / 4), np.sin(np.pi / 4), 0, 0])


# -- parser properties ------------------------------------------------------------------
ITEMS = normalise_output((2, 7, 8, 9))
DTYPE = record_dtype(ITEMS)
finite = st.floats(-200, 200, width=32)
station_rec = st.tuples(st.integers(1, 8), st.lists(finite, min_size=7, max_size=7), st.integers(0, 2**32 - 1))


def binary_record(station: int, vals: list[float], count: int) -> bytes:
    arr = np.zeros(1, DTYPE)
    arr["i2"], arr["i7"], arr["i8"], arr["i9"], arr["i1"] = vals[:3], vals[3:], count, count, b"\r\n"
    return HEADER.pack(SYNC, station, ord("C"), NO_ERROR, 0, DTYPE.itemsize) + arr.tobytes()


def ascii_record(station: int, vals: list[float], count: int) -> bytes:
    nums = " ".join(f"{v:.3f}" for v in vals) + f" {count} {count}"
    return f"{station:02d}  {nums}\r\n".encode()


def keys(rec) -> list[tuple]:
    return [(int(s), int(f)) for s, f in zip(rec.station, rec.frame)]


def no_sync(data: bytes) -> bytes:
    return data.replace(SYNC, b"L?")


@given(st.binary(max_size=3000))
def test_binary_parser_survives_random_bytes(data):
    parser = BinaryParser(ITEMS)
    rec = parser.feed(data)
    assert len(rec.position) == len(rec)


@given(st.binary(max_size=3000))
def test_ascii_parser_survives_random_bytes(data):
    parser = AsciiParser(ITEMS)
    rec = parser.feed(data)
    assert len(rec.position) == len(rec)


@given(st.lists(station_rec, min_size=1, max_size=10), st.lists(st.binary(max_size=40), min_size=1, max_size=10))
def test_binary_records_around_garbage_are_decoded(recs, garbage):
    stream = b"".join(no_sync(g) + binary_record(*r) for r, g in zip(recs, garbage * len(recs)))
    parser = BinaryParser(ITEMS)
    rec = parser.feed(stream)
    assert keys(rec) == [(s, c) for s, _, c in recs]
    np.testing.assert_array_equal(rec.position, np.array([v[:3] for _, v, _ in recs], np.float32))
    assert parser.errors == sum(bool(no_sync(g)) for g, _ in zip(garbage * len(recs), recs))


class RecordByRecord(BinaryParser):
    """The parser without its block path: the reference the block path must agree with."""

    def _whole_records(self, buf, pos, payloads, heads):
        return 0


@given(st.lists(st.tuples(station_rec, st.binary(max_size=12), st.integers(0, 60)), min_size=1, max_size=12),
       st.lists(st.integers(1, 400), max_size=8))
def test_binary_block_decoding_agrees_with_record_by_record(parts, chunks):
    # runs of good records, garbage between, some records cut short; fed in chunks
    data = b"".join(g + binary_record(*r)[: len(binary_record(*r)) - cut % 4 * cut] for r, g, cut in parts)
    block, single = BinaryParser(ITEMS), RecordByRecord(ITEMS)
    got: list = [[], []]
    pos = 0
    for c in chunks + [len(data)]:
        for out, parser in zip(got, (block, single)):
            out.append(parser.feed(data[pos : pos + c]))
        pos += c
    a, b = got
    assert [k for r in a for k in keys(r)] == [k for r in b for k in keys(r)]
    for field in ("position", "quaternion", "timestamp", "error"):
        np.testing.assert_array_equal(np.concatenate([getattr(r, field) for r in a]),
                                      np.concatenate([getattr(r, field) for r in b]))
    assert block.errors == single.errors


@given(st.lists(station_rec, min_size=2, max_size=10), st.integers(0, 9), st.integers(1, 45), st.lists(st.integers(1, 80), max_size=20))
# a read that ends one byte into the next record, its sync word half there: that record was once
# taken for the end of the cut one
@example([(1, [0.0] * 7, 0), (1, [0.0] * 7, 0), (1, [0.0] * 7, 1), (1, [0.0] * 7, 0)], 1, 1, [12, 80])
def test_binary_truncated_record_is_dropped_and_counted(recs, which, cut, chunks):
    which %= len(recs) - 1  # not the last: a cut last record just waits for more bytes
    parts = [binary_record(*r) for r in recs]
    parts[which] = parts[which][: len(parts[which]) - cut]
    data, parser, got = b"".join(parts), BinaryParser(ITEMS), []
    pos = 0
    for c in chunks + [len(data)]:
        got += keys(parser.feed(data[pos : pos + c]))
        pos += c
    assert got == [(s, c) for k, (s, _, c) in enumerate(recs) if k != which]
    assert parser.errors >= 1


@given(st.lists(station_rec, min_size=1, max_size=10), st.lists(st.binary(max_size=40), min_size=1, max_size=10))
def test_ascii_records_around_garbage_lines_are_decoded(recs, garbage):
    lines = [g.replace(b"\n", b" ") + b"\r\n" for g in garbage]
    stream = b"".join(lines[k % len(lines)] + ascii_record(*r) for k, r in enumerate(recs))
    parser = AsciiParser(ITEMS)
    rec = parser.feed(stream)
    assert keys(rec) == [(s, c) for s, _, c in recs]
    np.testing.assert_allclose(rec.position, np.array([v[:3] for _, v, _ in recs]), atol=6e-4)
    assert parser.errors <= len(recs)  # at most one per inserted garbage line


@settings(max_examples=200)
@given(st.lists(station_rec, min_size=2, max_size=10), st.integers(0, 9), st.integers(3, 30))
def test_ascii_cut_line_runs_into_the_next_which_survives(recs, which, cut):
    which %= len(recs) - 1
    lines = [ascii_record(*r) for r in recs]
    lines[which] = lines[which][: max(4, len(lines[which]) - cut)]
    parser = AsciiParser(ITEMS)
    rec = parser.feed(b"".join(lines))
    assert keys(rec) == [(s, c) for k, (s, _, c) in enumerate(recs) if k != which]
    assert parser.errors == 1


def test_replies_are_separated_from_data():
    parser = AsciiParser(ITEMS)
    rec = parser.feed(b"00\x15  000000FF\r\n" + ascii_record(3, [1.0] * 7, 5) + b"00ZE *ERROR* invalid command\r\n")
    assert keys(rec) == [(3, 5)]
    assert [r.command for r in rec.replies] == [0x15, ord("Z")]
    assert rec.replies[0].text == "000000FF" and not rec.replies[0].is_error
    assert rec.replies[1].is_error and "invalid command" in rec.replies[1].text


@given(st.lists(station_rec, min_size=2, max_size=10), st.integers(0, 9), st.sampled_from([0, 1, 6, 7]), st.integers(1, 255))
def test_binary_corrupted_header_loses_only_that_record(recs, which, byte, xor):
    which %= len(recs)
    parts = [bytearray(binary_record(*r)) for r in recs]
    parts[which][byte] ^= xor  # sync word or payload size
    parser = BinaryParser(ITEMS)
    rec = parser.feed(b"".join(bytes(p) for p in parts))
    assert keys(rec) == [(s, c) for k, (s, _, c) in enumerate(recs) if k != which]
    assert parser.errors >= 1


@given(st.lists(station_rec, min_size=2, max_size=10), st.integers(0, 9), st.data())
def test_ascii_corrupted_field_loses_only_that_line(recs, which, data):
    which %= len(recs)
    lines = [ascii_record(*r) for r in recs]
    digits = [i for i, b in enumerate(lines[which]) if i >= 4 and chr(b).isdigit()]
    pos = data.draw(st.sampled_from(digits))
    broken = bytearray(lines[which])
    broken[pos] = ord("#")
    lines[which] = bytes(broken)
    parser = AsciiParser(ITEMS)
    rec = parser.feed(b"".join(lines))
    assert keys(rec) == [(s, c) for k, (s, _, c) in enumerate(recs) if k != which]
    assert parser.errors == 1
