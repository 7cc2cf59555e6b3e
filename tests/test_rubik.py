"""Rubik cube over CAN: the DBC, the frame decoder/assembler, the driver and the
simulator, on python-can ``virtual`` buses (each test on its own channel).
The same end-to-end checks run on a real SocketCAN vcan0 in tests/test_rubik_vcan.py."""

from __future__ import annotations

import threading
import time
import uuid
from pathlib import Path

import can
import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from acq_clients.devices import DeviceState, driver_class
from acq_clients.devices.rubik import RubikCube
from acq_common.errors import CubeLayoutError, DeviceOpenError, UnsafeInterfaceError
from acq_synthetic.signals import SignalSource
from acq_wire.rubik import DBC_PATH, CubeAssembler, CubeLayout, load_layout
from formats.catalog import RUBIK_FACES
from replay.sim_rubik import RubikSimulator
from replay.simulators import open_simulator

LAYOUT = load_layout()
# Face base ids as PROTOCOLS.md gives them (the DBC is checked against them).
FACE_BASES = {"green": 0x7F4, "white": 0x7A0, "orange": 0x7DF, "blue": 0x7B5, "red": 0x7CA, "yellow": 0x78B}
N_TAXELS = 9


# -- helpers shared with the vcan tests ------------------------------------------
class SpySource:
    """The default signal source, keeping every block it hands out."""

    def __init__(self) -> None:
        self.inner = SignalSource("rubik")
        self.calls: list[tuple[str, np.ndarray, np.ndarray]] = []

    def block(self, name: str, t_s: np.ndarray) -> np.ndarray:
        values = self.inner.block(name, t_s)
        self.calls.append((name, np.array(t_s), values))
        return values

    def sent(self, name: str) -> tuple[np.ndarray, np.ndarray]:
        """(times, values) of every sample handed out for ``name``, in order."""
        calls = [(t, v) for n, t, v in self.calls if n == name]
        return np.concatenate([t for t, _ in calls]), np.concatenate([v for _, v in calls])


def read_until(cube: RubikCube, n_samples: int, timeout_s: float) -> list:
    """Read until ``n_samples`` cube samples (taxel frames) arrived or the timeout passed."""
    frames: list = []
    deadline = time.monotonic() + timeout_s
    while sum(f.stream == "rubik/taxels" for f in frames) < n_samples and time.monotonic() < deadline:
        frames += cube.read(0.1)
    return frames


def check_end_to_end(sim: RubikSimulator, cube: RubikCube, source: SpySource, frames: list) -> None:
    """Every received sample is exactly one sent sample, in order, at the simulator's rate."""
    taxels = [f for f in frames if f.stream == "rubik/taxels"]
    accel = [f for f in frames if f.stream == "rubik/accel"]
    assert len(taxels) == len(accel) and len(taxels) >= 20
    assert [(f.seq, f.t_ns) for f in taxels] == [(f.seq, f.t_ns) for f in accel]
    t_s, sent_tax = source.sent("rubik/taxels")
    _, sent_acc = source.sent("rubik/accel")
    k_of = np.rint(t_s * sim.rate_hz).astype(int)
    np.testing.assert_allclose(t_s, k_of / sim.rate_hz)  # sample k is due at k / rate
    index = {v.tobytes(): k for k, v in zip(k_of.tolist(), sent_tax)}
    acc_of = dict(zip(k_of.tolist(), sent_acc))
    for f in taxels:
        assert f.values.tobytes() in index, _explain_unsent(f, k_of, sent_tax)
    ks = [index[f.values.tobytes()] for f in taxels]
    assert ks == sorted(set(ks)) and set(ks) <= set(sim.sent_index)
    for k, f in zip(ks, accel):
        np.testing.assert_array_equal(f.values, acc_of[k])
        assert f.values.shape == (len(RUBIK_FACES), 3) and f.values.dtype == np.uint16
    assert cube.stats.parse_errors == 0
    # every sample sent between the first and last received one arrived or was counted as lost
    sent_between = [k for k in sim.sent_index if ks[0] <= k <= ks[-1]]
    assert len(ks) + cube.incomplete >= len(sent_between)
    if cube.incomplete == 0:
        assert [f.seq - taxels[0].seq for f in taxels] == [sent_between.index(k) for k in ks]
    t_ns = np.array([f.t_ns for f in taxels])
    assert np.all(np.diff(t_ns) > 0)
    rate = (ks[-1] - ks[0]) / ((t_ns[-1] - t_ns[0]) / 1e9)
    assert rate == pytest.approx(sim.rate_hz, rel=0.1)
    idx, sent = np.array(sim.sent_index), np.array(sim.sent_ns)
    assert (idx[-1] - idx[0]) / ((sent[-1] - sent[0]) / 1e9) == pytest.approx(sim.rate_hz, rel=0.1)


def _explain_unsent(frame, k_of: np.ndarray, sent_tax: np.ndarray) -> str:
    """Which sent samples the taxel frames of a never-sent (mixed) sample came from."""
    flat = sent_tax.reshape(len(sent_tax), -1)
    parts = []
    for msg in LAYOUT.messages:
        pos = msg.positions[msg.positions < flat.shape[1]]
        if len(pos):
            hits = np.flatnonzero((flat[:, pos] == frame.values.reshape(-1)[pos]).all(axis=1))
            parts.append(f"{msg.name}: k={k_of[hits].tolist()[:3]}")
    return f"received sample seq={frame.seq} was never sent; its frames match " + ", ".join(parts)


def channel() -> str:
    return f"rubik-test-{uuid.uuid4().hex[:8]}"


def sample_values(seed: int) -> np.ndarray:
    return np.random.default_rng(seed).integers(0, 4096, size=LAYOUT.width, dtype=np.uint16)


def feed_all(asm: CubeAssembler, frames, t: float = 0.0):
    out = []
    for msg, data in frames:
        done = asm.feed(msg.frame_id, data, t)
        if done is not None:
            out.append(done)
    return out


# -- the DBC -----------------------------------------------------------------------
def test_dbc_follows_the_protocol():
    assert len(LAYOUT.messages) == 18 and all(m.length == 8 and not m.is_extended for m in LAYOUT.messages)
    for msg in LAYOUT.messages:
        # where the message's values go: face and index 0..11 within the face (0-8 taxels, 9-11 accel)
        faces, idx = set(), []
        for p in msg.positions.tolist():
            if p < len(RUBIK_FACES) * N_TAXELS:
                faces.add(RUBIK_FACES[p // N_TAXELS])
                idx.append(p % N_TAXELS)
            else:
                q = p - len(RUBIK_FACES) * N_TAXELS
                faces.add(RUBIK_FACES[q // 3])
                idx.append(N_TAXELS + q % 3)
        (face,) = faces
        k = msg.frame_id - FACE_BASES[face]
        assert k in (0, 4, 8) and idx == [k, k + 1, k + 2, k + 3], msg.name
        assert msg.codec is not None and msg.lo == (0,) * 4 and msg.hi == (4095,) * 4


def test_dbc_ids_never_collide():
    ids = [m.frame_id for m in LAYOUT.messages]
    assert len(set(ids)) == len(ids) and max(ids) <= 0x7FF
    # even firmware that splits a face differently (id base+k, k = 0..11) stays inside its face's range
    spans = sorted((b, b + 11) for b in FACE_BASES.values())
    assert all(hi < next_lo for (_, hi), (next_lo, _) in zip(spans, spans[1:]))
    assert spans[-1][1] <= 0x7FF


def test_dbc_decodes_with_cantools():
    import cantools

    db = cantools.database.load_file(str(DBC_PATH))
    sample = sample_values(1)
    for msg, data in LAYOUT.encode(sample):
        decoded = db.decode_message(msg.frame_id, data)
        assert [decoded[s] for s in msg.signals] == sample[msg.positions].tolist()


def _edited_dbc(tmp_path: Path, old: str, new: str, count: int = 1) -> Path:
    text = DBC_PATH.read_text()
    assert old in text
    path = tmp_path / "edited.dbc"
    path.write_text(text.replace(old, new, count))
    return path


@pytest.mark.parametrize(
    ("old", "new", "error"),
    [
        ("BO_ 2040 GREEN_V4", "BO_ 2036 GREEN_V4", "share id 0x7F4"),
        (" SG_ accel_red_z ", " SG_ accel_red_q ", "names no cube channel"),
        (" SG_ accel_red_z ", " SG_ accel_green_x ", "accel_green_x in both GREEN_V8 and RED_V8"),
        ("BO_ 2036 GREEN_V0: 8 CUBE", "BO_ 2036 GREEN_V0: 8 CUBE garbage[", "cannot read DBC"),
    ],
)
def test_bad_dbc_is_refused_with_a_clear_error(tmp_path, old, new, error):
    with pytest.raises(CubeLayoutError, match=error.replace("[", r"\[")):
        CubeLayout.from_dbc(_edited_dbc(tmp_path, old, new))


def test_dbc_missing_a_channel_is_refused(tmp_path):
    path = _edited_dbc(tmp_path, ' SG_ accel_yellow_z : 48|16@1+ (1,0) [0|4095] "raw" Vector__XXX\n', "")
    with pytest.raises(CubeLayoutError, match="no signal for 1 channel.*accel_yellow_z"):
        CubeLayout.from_dbc(path)
    with pytest.raises(CubeLayoutError, match="cannot read DBC"):
        CubeLayout.from_dbc(tmp_path / "missing.dbc")


def test_other_signal_layouts_go_through_cantools(tmp_path):
    # signed signals are not the fast path: the same samples decode through cantools
    layout = CubeLayout.from_dbc(_edited_dbc(tmp_path, "@1+", "@1-", count=-1))
    assert all(m.codec is None for m in layout.messages)
    sample = sample_values(2)
    ((seq, got),) = feed_all(CubeAssembler(layout), layout.encode(sample))
    assert seq == 0 and np.array_equal(got, sample)
    assert [d for _, d in layout.encode(sample)] == [d for _, d in LAYOUT.encode(sample)]


# -- the assembler -------------------------------------------------------------------
samples_st = st.lists(st.integers(0, 2**32 - 1), min_size=1, max_size=6)


@settings(max_examples=60, deadline=None)
@given(seeds=samples_st, data=st.data())
def test_samples_survive_any_frame_order(seeds, data):
    asm = CubeAssembler(LAYOUT, cycle_gap_s=0.005)
    got = []
    for i, seed in enumerate(seeds):
        frames = data.draw(st.permutations(LAYOUT.encode(sample_values(seed))))
        got += feed_all(asm, frames, t=i * 0.01)
    assert [s for s, _ in got] == list(range(len(seeds)))
    for (_, values), seed in zip(got, seeds):
        np.testing.assert_array_equal(values, sample_values(seed))
    assert asm.parse_errors == 0 and asm.incomplete == 0


@settings(max_examples=80, deadline=None)
@given(
    cycles=st.lists(
        st.tuples(st.integers(0, 2**32 - 1), st.sets(st.integers(0, len(LAYOUT.messages) - 1), max_size=18)),
        min_size=1, max_size=8,
    ),
    data=st.data(),
)
def test_incomplete_samples_are_counted_and_never_mixed(cycles, data):
    """Cycles of 10 ms, each missing a random set of frames, arrive in random order."""
    asm = CubeAssembler(LAYOUT, cycle_gap_s=0.005)
    got = []
    for i, (seed, missing) in enumerate(cycles):
        frames = [f for j, f in enumerate(LAYOUT.encode(sample_values(seed))) if j not in missing]
        frames = data.draw(st.permutations(frames))
        for j, (msg, payload) in enumerate(frames):
            done = asm.feed(msg.frame_id, payload, i * 0.01 + j * 1e-4)
            if done is not None:
                got.append(done)
    seen = [(seed, not missing) for seed, missing in cycles if len(missing) < len(LAYOUT.messages)]
    complete = [seed for seed, ok in seen if ok]
    # a partial first cycle is where listening started; a partial last one is still open
    lost = sum(not ok for _, ok in seen) - (bool(seen) and not seen[0][1]) - (len(seen) > 1 and not seen[-1][1])
    assert asm.incomplete == lost
    assert [s.tobytes() for _, s in got] == [sample_values(seed).tobytes() for seed in complete]
    start = 1 if seen and not seen[0][1] else 0
    assert [s for s, _ in got] == [i - start for i, (_, ok) in enumerate(seen) if ok]


frame_st = st.tuples(
    st.one_of(st.sampled_from([m.frame_id for m in LAYOUT.messages]), st.integers(0, 2**29 - 1)),
    st.binary(max_size=8),
    st.booleans(), st.booleans(), st.booleans(),
)


@settings(max_examples=200, deadline=None)
@given(frames=st.lists(frame_st, max_size=60))
def test_any_frames_are_counted_never_raise(frames):
    asm = CubeAssembler(LAYOUT)
    emitted = 0
    for fid, payload, ext, err, rtr in frames:
        done = asm.feed(fid, payload, 0.0, is_extended=ext, is_error=err, is_remote=rtr)
        if done is not None:
            emitted += 1
            assert done[1].max(initial=0) <= 4095
    assert emitted == asm.completed <= len(frames) // 18
    assert asm.parse_errors <= len(frames)


def _invalid_frame(draw) -> tuple:
    ids = [m.frame_id for m in LAYOUT.messages]
    kind = draw(st.sampled_from(["unknown", "extended", "dlc", "range", "error", "remote"]))
    if kind == "unknown":
        fid = draw(st.integers(0, 0x7FF).filter(lambda i: i not in ids))
        return fid, draw(st.binary(max_size=8)), {}
    if kind == "dlc":
        return draw(st.sampled_from(ids)), draw(st.binary(max_size=7)), {}
    if kind == "range":
        vals = draw(st.lists(st.integers(0, 65535), min_size=4, max_size=4).filter(lambda v: max(v) > 4095))
        return draw(st.sampled_from(ids)), np.array(vals, "<u2").tobytes(), {}
    flag = {"extended": "is_extended", "error": "is_error", "remote": "is_remote"}[kind]
    return draw(st.sampled_from(ids)), bytes(8), {flag: True}


@settings(max_examples=80, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(seeds=samples_st, data=st.data())
def test_malformed_frames_between_good_ones_are_counted(seeds, data):
    asm = CubeAssembler(LAYOUT, cycle_gap_s=0.005)
    errors: list[str] = []
    asm.on_error = errors.append
    got, n_bad = [], 0
    for i, seed in enumerate(seeds):
        for msg, payload in LAYOUT.encode(sample_values(seed)):
            for _ in range(data.draw(st.integers(0, 2))):
                fid, junk, flags = _invalid_frame(data.draw)
                assert asm.feed(fid, junk, i * 0.01, **flags) is None
                n_bad += 1
            done = asm.feed(msg.frame_id, payload, i * 0.01)
            if done is not None:
                got.append(done)
    assert asm.parse_errors == n_bad == len(errors) and asm.incomplete == 0
    assert [s.tobytes() for _, s in got] == [sample_values(s).tobytes() for s in seeds]


def test_malformed_frame_messages():
    asm = CubeAssembler(LAYOUT)
    errors: list[str] = []
    asm.on_error = errors.append
    asm.feed(0x123, bytes(8))
    asm.feed(0x7F4, bytes(6))
    asm.feed(0x7F4, np.array([1, 2, 4096, 3], "<u2").tobytes())
    asm.feed(0x7F4, bytes(8), is_extended=True)
    asm.feed(0x7F4, bytes(8), is_error=True)
    asm.feed(0x7F4, b"", is_remote=True)
    assert errors == [
        "unknown CAN id 0x123",
        "GREEN_V0 (0x7F4): 6 data bytes instead of 8",
        "GREEN_V0 (0x7F4): value 4096 outside [0, 4095]",
        "unknown CAN id 0x7F4 (29-bit)",
        "CAN error frame",
        "GREEN_V0 (0x7F4): remote frame",
    ]


# -- driver and simulator on a virtual bus --------------------------------------------
def test_driver_and_simulator_end_to_end():
    source = SpySource()
    sim = RubikSimulator.open(rate_hz=100, source=source, channel=channel(), keep_send_times=True)
    assert sim.driver_config["interface"] == "virtual"
    cube = RubikCube(**sim.driver_config)
    try:
        cube.open()
        cube.start()  # the virtual bus delivers only to buses that exist: open the driver first
        sim.start()
        frames = read_until(cube, 60, timeout_s=30)
    finally:
        sim.stop()
        cube.close()
    assert sim.send_errors == 0 and sim.frames_sent == 18 * sim.records_sent
    check_end_to_end(sim, cube, source, frames)
    assert cube.stats.frames["rubik/taxels"] == cube.stats.frames["rubik/accel"] == len(frames) // 2


def test_simulator_table_and_driver_table():
    assert driver_class("rubik") is RubikCube
    sim = open_simulator("rubik", rate_hz=50)
    try:
        assert isinstance(sim, RubikSimulator) and sim.rate_hz == 50
        assert set(sim.driver_config) == {"interface", "channel"}
        cube = RubikCube(**sim.driver_config, rate_hz=50)
        assert cube.describe()["bitrate"] == 1_000_000 and cube.describe()["interface"] == "virtual"
        assert cube.assembler.cycle_gap_s == pytest.approx(0.01)
    finally:
        sim.stop()


def _send(bus: can.BusABC, frames, t: float) -> None:
    for msg, data in frames:
        bus.send(can.Message(arbitration_id=msg.frame_id, data=data, is_extended_id=False, timestamp=t))


def test_driver_counts_bad_frames_and_keeps_good_samples():
    ch = channel()
    clock_skew = 10**12  # the driver's clock runs 1000 s ahead of the system clock
    cube = RubikCube(interface="virtual", channel=ch, latency_ns=2_000_000, clock=lambda: time.time_ns() + clock_skew)
    sender = can.Bus(interface="virtual", channel=ch, preserve_timestamps=True)
    samples = [sample_values(s) for s in range(5)]
    t0 = time.time()
    try:
        cube.open()
        cube.start()
        _send(sender, LAYOUT.encode(samples[0]), t0)
        junk = [
            can.Message(arbitration_id=0x123, data=bytes(8), is_extended_id=False, timestamp=t0),
            can.Message(arbitration_id=0x7F4, data=bytes(8), is_extended_id=True, timestamp=t0),
            can.Message(arbitration_id=0x7A4, data=bytes(5), is_extended_id=False, timestamp=t0),
            can.Message(arbitration_id=0x7A4, data=bytes.fromhex("ffff000000000000"), is_extended_id=False, timestamp=t0),
            can.Message(is_error_frame=True, timestamp=t0),
            can.Message(arbitration_id=0x7CA, is_remote_frame=True, dlc=8, is_extended_id=False, timestamp=t0),
        ]
        for m in junk:
            sender.send(m)
        frames1 = LAYOUT.encode(samples[1])
        _send(sender, frames1[:7] + frames1[8:], t0 + 0.01)  # a middle frame lost
        frames2 = LAYOUT.encode(samples[2])
        _send(sender, frames2[1:], t0 + 0.02)  # the first frame lost: only the silence ends it
        _send(sender, LAYOUT.encode(samples[3])[:9], t0 + 0.03)
        for m in junk[:3]:
            sender.send(m)  # junk in the middle of a sample does not break it
        _send(sender, LAYOUT.encode(samples[3])[9:], t0 + 0.031)
        _send(sender, LAYOUT.encode(samples[4]), t0 + 0.04)
        frames = read_until(cube, 3, timeout_s=10)
        frames += cube.read(0.2)
    finally:
        sender.shutdown()
        cube.close()
    taxels = [f for f in frames if f.stream == "rubik/taxels"]
    assert [f.seq for f in taxels] == [0, 3, 4]
    for f, k in zip(taxels, [0, 3, 4]):
        np.testing.assert_array_equal(f.values, LAYOUT.split(samples[k])["rubik/taxels"])
    assert cube.stats.parse_errors == 9 and cube.stats.dropped == 2 and cube.incomplete == 2
    assert cube.stats.last_error == "WHITE_V4 (0x7A4): 5 data bytes instead of 8"
    # t_ns: arrival of the completing frame on the driver's clock, latency corrected
    expected = (t0 + np.array([0.0, 0.031, 0.04])) * 1e9 + clock_skew - 2_000_000
    np.testing.assert_allclose([f.t_ns for f in taxels], expected, atol=1e6)


def test_incomplete_reason_names_the_missing_frames():
    cube = RubikCube(interface="virtual", channel=channel())
    asm = cube.assembler
    frames = LAYOUT.encode(sample_values(0))
    feed_all(asm, frames)
    feed_all(asm, frames[:5] + frames[6:])
    feed_all(asm, frames[:1])
    assert cube.incomplete == 1
    assert cube.stats.last_error == "incomplete cube sample 1: missing WHITE_V8 (0x7A8)"


def test_bus_down_is_a_disconnect_and_the_driver_reconnects():
    source = SpySource()
    sim = RubikSimulator.open(rate_hz=100, source=source, channel=channel())
    cube = RubikCube(**sim.driver_config)
    cube.retry_interval_s = 0.05
    try:
        cube.open()
        cube.start()
        sim.start()
        before = [f for f in read_until(cube, 5, timeout_s=10) if f.stream == "rubik/taxels"]
        assert before
        cube._bus.shutdown()  # the bus goes away under the driver
        assert cube.read(0.1) == [] and cube.state == DeviceState.LOST
        assert "went down" in cube.stats.last_error
        frames = read_until(cube, 5, timeout_s=10)
    finally:
        sim.stop()
        cube.close()
    assert cube.stats.reconnects == 1 and cube.state == DeviceState.CLOSED
    taxels = [f for f in frames if f.stream == "rubik/taxels"]
    assert len(taxels) >= 5 and taxels[0].seq > before[-1].seq  # seq goes on after the reconnection


# -- configuration errors ---------------------------------------------------------------
def test_udp_multicast_is_refused(monkeypatch):
    with pytest.raises(UnsafeInterfaceError, match="refusing python-can interface 'udp_multicast'"):
        RubikCube(interface="udp_multicast", channel="239.74.163.2")
    with pytest.raises(UnsafeInterfaceError):
        RubikSimulator.open(interface="udp_multicast", channel="239.74.163.2")
    # nor can python-can's environment configuration sneak it in
    monkeypatch.setenv("CAN_INTERFACE", "udp_multicast")
    with pytest.raises(UnsafeInterfaceError):
        RubikCube(interface=None, channel="239.74.163.2")


def test_unknown_interface_or_missing_bus_is_a_clear_open_error():
    with pytest.raises(DeviceOpenError, match="bad CAN bus configuration"):
        RubikCube(interface="no_such_interface", channel="x")
    with pytest.raises(DeviceOpenError, match="not a serial port"):
        RubikCube(port="/dev/ttyUSB0")
    with pytest.raises(DeviceOpenError, match="rubik simulator: cannot open CAN bus socketcan:nosuchcan9"):
        RubikSimulator.open(interface="socketcan", channel="nosuchcan9")
    cube = RubikCube(interface="socketcan", channel="nosuchcan9")
    with pytest.raises(DeviceOpenError, match="cannot open CAN bus socketcan:nosuchcan9"):
        cube.open()
    assert cube.state == DeviceState.CLOSED


class StallingSource(SpySource):
    """Stalls the simulator thread once, as a starved machine would."""

    def __init__(self, stall_at_s: float, stall_s: float) -> None:
        super().__init__()
        self.stall_at_s, self.stall_s = stall_at_s, stall_s
        self.stalled = threading.Event()

    def block(self, name: str, t_s: np.ndarray) -> np.ndarray:
        if t_s[0] >= self.stall_at_s and not self.stalled.is_set():
            self.stalled.set()
            threading.Event().wait(self.stall_s)  # the injected stall itself, not a wait for a result
        return super().block(name, t_s)


def stream_through_a_stall(**sim_options):
    """60 samples read from a simulator whose source stalls for 0.3 s after 0.1 s."""
    source = StallingSource(stall_at_s=0.1, stall_s=0.3)
    sim = RubikSimulator.open(rate_hz=100, source=source, channel=channel(), **sim_options)
    cube = RubikCube(**sim.driver_config)
    try:
        cube.open()
        cube.start()
        sim.start()
        frames = read_until(cube, 60, timeout_s=30)
    finally:
        sim.stop()
        cube.close()
    return source, sim, cube, frames


def test_on_the_lossless_virtual_bus_late_samples_are_sent_late_not_lost():
    source, sim, cube, frames = stream_through_a_stall()
    assert source.stalled.is_set() and sim.samples_skipped == 0
    seqs = [f.seq for f in frames if f.stream == "rubik/taxels"]
    assert seqs == list(range(seqs[0], seqs[0] + len(seqs)))  # the stall left no gap
    assert cube.stats.dropped == 0 and cube.stats.parse_errors == 0


def test_simulator_skips_samples_it_is_too_late_for():
    source, sim, cube, frames = stream_through_a_stall(keep_send_times=True, skip_late=True)
    assert source.stalled.is_set() and sim.samples_skipped >= 10
    sent = sim.sent_index
    assert sent == sorted(set(sent)) and sim.records_sent == len(sent)
    assert sim.records_sent + sim.samples_skipped == sent[-1] + 1  # every k sent or skipped
    assert sent[10] >= 10 + 10  # the samples due during the stall were never sent late
    # the skipped samples left no trace on the bus: no mixed sample
    check_end_to_end(sim, cube, source, frames)


def test_simulator_follows_a_schedule_and_stops_at_its_end():
    times = [0.0, 0.1, 0.15, 0.35, 0.4]  # irregular, as in a recording
    source = SpySource()
    # nominal 2 Hz: a sample may be sent up to 125 ms late before it is skipped
    sim = RubikSimulator.open(rate_hz=2, source=source, channel=channel(), keep_send_times=True,
                              schedule=lambda k: times[k] if k < len(times) else None)
    cube = RubikCube(**sim.driver_config, cycle_gap_s=0.02)
    try:
        cube.open()
        cube.start()
        sim.anchor = time.monotonic() + 0.05
        sim.start()
        sim._thread.join(timeout=30)
        assert not sim._thread.is_alive()  # finished with the schedule
        frames = read_until(cube, sim.records_sent, timeout_s=30)
    finally:
        sim.stop()
        cube.close()
    t_s, _ = source.sent("rubik/taxels")
    assert t_s.tolist() == times  # every sample taken from the source at its scheduled time
    assert sim.records_sent + sim.samples_skipped == len(times) and sim.records_sent >= 1
    taxels = [f for f in frames if f.stream == "rubik/taxels"]
    assert [f.seq for f in taxels] == list(range(sim.records_sent))
    sent = (np.array(sim.sent_ns) - sim.sent_ns[0]) / 1e9
    scheduled = np.array(times)[sim.sent_index] - times[sim.sent_index[0]]
    np.testing.assert_allclose(sent, scheduled, atol=0.15)  # at the scheduled instants, not at 2 Hz


def test_worked_example_of_docs():
    # docs/can.md: white face, third frame
    msg = LAYOUT.lookup(0x7A8)
    assert msg.name == "WHITE_V8" and msg.decode(bytes.fromhex("D2000C08FF071006")) == (210, 2060, 2047, 1552)
    assert [LAYOUT.specs[0].channels[p] if p < 54 else LAYOUT.specs[1].channels[p - 54] for p in msg.positions] == [
        "white.t8", "white.x", "white.y", "white.z"]


def test_a_recording_replays_through_the_bus_exactly():
    from formats.meta import Header
    from formats.recording import Recording, StreamData
    from replay.recorded import RecordedSource

    n = 40
    t_s = np.arange(n) * 0.02 + np.random.default_rng(5).uniform(0, 0.004, n)  # 50 Hz with jitter
    t_ns = 1_700_000_000_000_000_000 + np.rint(t_s * 1e9).astype(np.int64)
    values = {name: SignalSource("rubik", seed=9).block(name, t_s) for name in ("rubik/taxels", "rubik/accel")}
    streams = {name: StreamData(name, t_ns, np.arange(n), v) for name, v in values.items()}
    rec = Recording("cube.mcap", "mcap", Header(device="rubik", streams=list(streams)), streams=streams)
    src = RecordedSource(rec)
    sim = RubikSimulator.open(rate_hz=src.rate_hz(), source=src, schedule=src.schedule, channel=channel(),
                              keep_send_times=True)
    cube = RubikCube(**sim.driver_config, rate_hz=50)
    try:
        cube.open()
        cube.start()
        sim.start()
        sim.anchor = time.monotonic() + 0.05  # a replaying cube waits for its anchor
        sim._thread.join(timeout=30)
        frames = read_until(cube, sim.records_sent, timeout_s=30)
    finally:
        sim.stop()
        cube.close()
    assert sim.records_sent + sim.samples_skipped == n and sim.records_sent >= n // 2
    got = {name: np.stack([f.values for f in frames if f.stream == name]) for name in values}
    for name, v in values.items():
        np.testing.assert_array_equal(got[name], v[sim.sent_index])  # the recorded values, in order
