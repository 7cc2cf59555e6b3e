"""Garbage on a device's link is never a sample: every driver rejects what its protocol cannot
produce and counts it (real ptys, the simulators' own bytes as the truth), and the run's
verdict and ``handle inspect`` say so (a real router, a whole client)."""

from __future__ import annotations

import time

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from acq_clients.devices.cyberglove import CyberGlove
from acq_clients.devices.devclock import ArrivalGate
from acq_clients.devices.polhemus import Liberty
from acq_clients.devices.sensing_can import SensingCan
from acq_clients.devices.tekscan import TekscanGrip
from acq_wire.cyberglove import GloveParser, decode_timestamps
from acq_wire.framing import FrameDecoder
from acq_wire.polhemus import BinaryParser, normalise_output
from acq_wire.sensing_can import PAYLOAD_BYTES, SENSING_CAN_FORMAT, pack_sample, unpack_samples
from acq_wire.tekscan import TEKSCAN_FORMAT
from replay.garbage import GarbageInjector
from replay.simulators import open_simulator
from tests.support.devices import read_until
from tests.support.zenoh_router import lab, procs  # noqa: F401  (fixtures)

RATES = (10.0, 100.0, 400.0)  # bursts per second against 100-500 records per second
GLOVE_N = 22


class Truth:
    """What a simulator really sent, record by record: the tail of each streamed record it built
    (the garbage it was given goes before it), keyed by the sample number the driver gives it."""

    def __init__(self, sim, size, key) -> None:
        self.records: dict[int, bytes] = {}
        self.order: list[int] = []
        built = sim.next_record

        def next_record(t_s: float) -> bytes:
            out = built(t_s)
            if out:
                tail = out[-size():]
                k = key(tail, len(self.order))
                self.records[k] = tail
                self.order.append(k)
            return out

        sim.next_record = next_record


def _framed_key(fmt):
    def key(tail: bytes, _: int) -> int:
        (packet,) = FrameDecoder(fmt).feed(tail)
        return packet.seq
    return key


def _glove(sim):
    return Truth(sim, lambda: 1 + GLOVE_N + 1, lambda tail, i: i), CyberGlove(port=sim.driver_config["port"])


def _stamp_number(tail: bytes, _: int) -> int:
    """A stamped glove record's number in its stream: its millisecond stamp over the 10 ms period."""
    return round(decode_timestamps(np.frombuffer(tail[1 + GLOVE_N : 6 + GLOVE_N], np.uint8).reshape(1, 5))[0] / 10)


def _glove_stamped(sim):
    truth = Truth(sim, lambda: 1 + GLOVE_N + 5 + 1, _stamp_number)
    return truth, CyberGlove(port=sim.driver_config["port"], timestamp=True)


def _tekscan(sim):
    truth = Truth(sim, lambda: TEKSCAN_FORMAT.overhead() + sim.elements, _framed_key(TEKSCAN_FORMAT))
    return truth, TekscanGrip(port=sim.driver_config["port"], rate_hz=500)


def _sensing_can(sim):
    truth = Truth(sim, lambda: SENSING_CAN_FORMAT.overhead() + PAYLOAD_BYTES, _framed_key(SENSING_CAN_FORMAT))
    return truth, SensingCan(port=sim.driver_config["port"])


def _polhemus(sim):
    size = lambda: sim._layout(ord("C")).template.nbytes  # noqa: E731  (every active station's record)
    parser = BinaryParser(normalise_output((2, 7, 8, 9, 1)))
    return Truth(sim, size, lambda tail, i: int(parser.feed(tail).frame[0])), Liberty(port=sim.driver_config["port"])


def _glove_sample(truth, f, seq) -> bool:
    return truth.records.get(seq, b"")[1 : 1 + GLOVE_N] == f.values.tobytes()


def _framed_sample(truth, f, seq) -> bool:
    return truth.records.get(seq, b"")[-2 - len(f.values.tobytes()) : -2] == f.values.tobytes()


def _can_sample(truth, f, seq) -> bool:
    raw = truth.records.get(seq)
    return raw is not None and np.array_equal(unpack_samples(raw[-2 - PAYLOAD_BYTES : -2])[0][0], f.values)


def _liberty_sample(truth, f, seq) -> bool:
    raw = truth.records.get(seq)
    if raw is None:
        return False
    rec = BinaryParser(normalise_output((2, 7, 8, 9, 1))).feed(raw + raw[:2])  # (a record is taken when another follows)
    pos = f.values[rec.station - 1, :3]
    return bool(np.array_equal(pos, rec.position.astype(np.float32)) and (rec.frame == f.seq).all())


DEVICES = {  # case -> (simulator options, truth and driver, the sample stream, sample check)
    "cyberglove": ({}, _glove_stamped, "cyberglove/joints", _glove_sample),
    "cyberglove-plain": ({}, _glove, "cyberglove/joints", _glove_sample),
    "tekscan": ({"rate_hz": 500}, _tekscan, "tekscan/pressure", _framed_sample),
    "sensing_can": ({}, _sensing_can, "sensing_can/taxels", _can_sample),
    "polhemus": ({"stations": (1, 2)}, _polhemus, "polhemus/pose", _liberty_sample),
}


@pytest.mark.parametrize("rate", RATES, ids=[f"{r:g}-per-s" for r in RATES])
@pytest.mark.parametrize("case", sorted(DEVICES))
def test_garbage_at_several_rates_is_never_stored_as_a_sample_and_always_counted(busy, case, rate):
    """On a machine whose two cores are busy, no piece of garbage is stored and no real sample is
    lost to it. The glove without its timestamps ("plain") numbers nothing: a record-shaped piece
    of garbage whose bytes it could send is told by its step from the hand's records
    (``implausible``, docs/devices.md), not by its arrival."""
    options, make, stream, is_sample = DEVICES[case]
    device = case.partition("-")[0]
    sim = open_simulator(device, **options)
    truth, dev = make(sim)
    noise = GarbageInjector(device, sim, rate, seed=int(rate))
    sim.start()
    try:
        dev.open()
        dev.start()
        noise.start()
        frames = read_until(dev, lambda fs: False, timeout=3.0)
        noise.stop()
        # the last burst goes out before the next record: read until three came after it
        frames += read_until(dev, lambda fs: sum(f.stream == stream for f in fs) >= 3, 2.0)
        dev.stop()
    finally:
        noise.stop()
        dev.close()
        sim.stop()
    samples = [f for f in frames if f.stream == stream]
    foreign = [f.seq for f in samples if not is_sample(truth, f, f.seq)]
    seqs = [f.seq for f in samples]
    assert seqs == sorted(set(seqs)), "a sample twice, or out of order"
    rejected = getattr(dev.stats, "rejected", {})
    assert not foreign, f"{len(foreign)} of {len(samples)} samples were never sent (seq {foreign[:5]}; {dev.stats})"
    # every real sample up to the last one read, from the stream's first on: none lost to the garbage
    assert seqs == list(range(truth.order[0], seqs[-1] + 1)), f"a real sample lost ({dev.stats})"
    assert dev.stats.parse_errors > 0 and sum(rejected.values()) >= noise.bursts["lookalike"] - 1, (dev.stats, noise.bursts)


# -- a start drops what waits in the port ---------------------------------------------------------
@pytest.mark.parametrize("device", ["tekscan", "sensing_can"])
def test_a_start_drops_what_waits_in_the_port(device):
    """Frames the device sent after the last stop's drain (here: ten of another stream, seq 500 on)
    wait in the port: the next start reads from its own first frame on."""
    options, make, stream, is_sample = DEVICES[device]
    sim = open_simulator(device, **options)
    truth, dev = make(sim)
    fmt = TEKSCAN_FORMAT if device == "tekscan" else SENSING_CAN_FORMAT
    size = sim.elements if device == "tekscan" else PAYLOAD_BYTES
    stale = bytes([7]) * size if device == "tekscan" else pack_sample(np.full((10, 4), 7), np.zeros((10, 3)))
    sim.start()
    try:
        dev.open()
        dev.start()
        read_until(dev, lambda fs: len(fs) >= 5)
        dev.stop()
        sim.send(b"".join(fmt.encode_data(500 + k, stale) for k in range(10)))
        dev.start()
        frames = [f for f in read_until(dev, lambda fs: len(fs) >= 10) if f.stream == stream]
    finally:
        dev.close()
        sim.stop()
    base = dev._seq._base  # the new stream's numbers go on after the last one's
    assert frames and frames[0].seq == base  # its frame 0
    assert all(is_sample(truth, f, f.seq - base) for f in frames)
    assert dev.stats.dropped == 0 and not dev.stats.rejected


# -- per parser: random bytes among valid records never make a frame that was not sent ----------
NOISE = st.one_of(
    st.binary(max_size=80),
    st.lists(st.sampled_from(b"\x00SG\xff\x01\xa5\x54\x43DRELY\r\n"), max_size=80).map(bytes),
)
FUZZ = settings(max_examples=60, deadline=None, suppress_health_check=[HealthCheck.too_slow])
PERIOD_NS = 10_000_000


class FakeClock:
    def __init__(self) -> None:
        self.t = 0

    def __call__(self) -> int:
        return self.t


def _driver(cls, **config):
    dev = cls(port="", **config)
    dev.gate = ArrivalGate(clock=FakeClock())
    dev.gate.start(PERIOD_NS)
    return dev


def _feed(dev, chunks, decode) -> list:
    """Each chunk (noise, then a record) read ``delay`` after the record was due; returns the frames."""
    out = []
    for k, (noise, record, delay) in enumerate(chunks):
        dev.gate.clock.t = k * PERIOD_NS + delay
        out += decode(noise + record, 1_700_000_000_000_000_000 + dev.gate.clock.t)
    return out


def _glove_record(values: bytes) -> bytes:
    return b"S" + values + b"\x00"


GLOVE_STEP = st.binary(min_size=GLOVE_N, max_size=GLOVE_N)  # a hand's step: each byte -3..3 counts
DELAY = st.integers(0, PERIOD_NS // 2)


def hand_walk(start: bytes, steps: list[bytes]) -> list[bytes]:
    """A hand's records: from ``start`` (sensor bytes), each sensor stepping -3..3 counts a period."""
    v = np.frombuffer(start, np.uint8).astype(int) % 254 + 1
    out = []
    for step in steps:
        v = np.clip(v + np.frombuffer(step, np.uint8).astype(int) % 7 - 3, 1, 254)
        out.append(v.astype(np.uint8).tobytes())
    return out


@FUZZ
@given(GLOVE_STEP, st.lists(st.tuples(st.one_of(NOISE, st.none()), GLOVE_STEP, DELAY), min_size=1, max_size=40),
       st.integers(0, 2**32 - 1))
def test_glove_parser_and_clock_never_yield_a_record_not_sent(start, chunks, seed):
    """Noise, or (None) a look-alike of the simulator's kind: 22 random bytes, each drawn anew
    (look-alikes close to the hand's records, or to each other, are the rule's limit: docs/devices.md)."""
    dev = _driver(CyberGlove)
    dev.parser = GloveParser(GLOVE_N)
    dev._period_ns = PERIOD_NS
    rng = np.random.default_rng(seed)
    sent = hand_walk(start, [s for _, s, _ in chunks])
    noise = [n if n is not None else b"S" + rng.integers(1, 256, GLOVE_N, dtype=np.uint8).tobytes() + b"\x00"
             for n, _, _ in chunks]
    frames = _feed(dev, [(n, _glove_record(v), d) for n, (_, _, d), v in zip(noise, chunks, sent)], dev._decode)
    dev._stop()  # (no port) what is still held is released, as at a stop
    frames += dev.release_held()
    assert [f.values.tobytes() for f in frames] == sent[: len(frames)] and len(frames) >= len(sent) - 1


TEK_VALUES = st.binary(min_size=361, max_size=361)


@FUZZ
@given(st.lists(st.tuples(NOISE, TEK_VALUES, DELAY), min_size=1, max_size=30), st.integers(1000, (1 << 16) - 1))
def test_tekscan_decoder_and_counter_never_yield_a_frame_not_sent(chunks, fake_seq):
    dev = _driver(TekscanGrip)
    dev.period_ns = PERIOD_NS
    decoder = FrameDecoder(TEKSCAN_FORMAT)
    fake = TEKSCAN_FORMAT.encode_data(fake_seq, bytes(361))  # well framed, its counter out of sequence
    stream = [(n + (fake if k == len(chunks) // 2 else b""), TEKSCAN_FORMAT.encode_data(k, v), d)
              for k, (n, v, d) in enumerate(chunks)]
    frames = _feed(dev, stream, lambda data, now: dev._decode(decoder.feed(data), now))
    assert all(f.values.tobytes() == chunks[f.seq][1] for f in frames)
    assert len(frames) >= len(chunks) - 1


@FUZZ
@given(st.lists(st.tuples(NOISE, st.binary(min_size=40, max_size=40), DELAY), min_size=1, max_size=30))
def test_sensing_can_decoder_and_counter_never_yield_a_frame_not_sent(chunks):
    dev = _driver(SensingCan)
    dev.period_ns = PERIOD_NS
    decoder = FrameDecoder(SENSING_CAN_FORMAT)
    payloads = [pack_sample(np.frombuffer(v, np.uint8).reshape(10, 4), np.zeros((10, 3))) for _, v, _ in chunks]
    frames = _feed(dev, [(n, SENSING_CAN_FORMAT.encode_data(k, p), d) for k, ((n, _, d), p) in
                         enumerate(zip(chunks, payloads))], lambda data, now: dev._decode(decoder.feed(data), now))
    taxels = [f for f in frames if f.stream == "sensing_can/taxels"]
    assert all(f.values.tobytes() == chunks[f.seq][1] for f in taxels) and len(taxels) >= len(chunks) - 1


# -- a whole client, a real router: the verdict and inspect name what was thrown away -------------
@pytest.mark.parametrize("stamped", [True, False], ids=["timestamp", "plain"])
def test_garbage_in_a_run_is_in_its_verdict_and_inspect_and_never_in_its_files(lab, stamped):
    import json
    import os

    from importers import load
    from tests.support.zenoh_router import handle, wait_until

    sim = lab.sims["g"] = open_simulator("cyberglove", rate_hz=100).start()
    if stamped:
        truth = Truth(sim, lambda: 1 + GLOVE_N + 5 + 1, _stamp_number)
    else:  # each run's stream starts anew: its record s is the one the glove sent s-th since
        truth = Truth(sim, lambda: 1 + GLOVE_N + 1, lambda tail, i: i)
    starts: list[int] = []  # the records sent before each stream began
    start_streaming = sim.start_streaming
    sim.start_streaming = lambda: (starts.append(len(truth.order)), start_streaming())
    lab.start_server()
    lab.start_client("g", *(("--option", "timestamp=true") if stamped else ()))

    def state() -> str:
        code, out, _ = handle("status", "--connect", lab.endpoint, "--json", "--timeout", "5")
        return (json.loads(out)["clients"].get("g") or {}).get("state", "") if code == 0 else ""

    wait_until(lambda: state() == "idle", 15, "g idle")
    session = os.path.join(lab.server_dir, "s1", "session.json")
    for run, rate in enumerate(RATES, start=1):
        first = len(truth.order)
        assert handle("run", "start", "--connect", lab.endpoint, "--at", "+0.2s")[0] == 0
        wait_until(lambda: len(truth.order) > first + 20, 10, "recording")
        noise = GarbageInjector("cyberglove", sim, rate, seed=run).start()
        time.sleep(2.0)  # the run's length: garbage arrives all along it
        noise.stop()
        code, out, err = handle("run", "stop", "--connect", lab.endpoint, "--at", "+0.3s")
        assert code == 3 and "rejected" in out and "parse error" in out, out + err  # the operator is told
        verdict = json.load(open(session))["runs"][run - 1]
        assert verdict["coverage"] == "incomplete"
        reasons = verdict["clients"]["g"]["coverage"]["reasons"]
        assert any("frame(s) rejected" in r for r in reasons) and any("parse error" in r for r in reasons)
        for sfx in ("xml", "mcap"):
            path = os.path.join(lab.client_dir("g"), "s1", f"run-{run:03d}", f"g.{sfx}")
            rec = load(path)
            assert rec.footer.parse_errors > 0 and sum(rec.footer.rejected.values()) >= noise.bursts["lookalike"] - 1
            joints = rec.streams["cyberglove/joints"]
            for seq, values in zip(joints.seq.tolist(), joints.values):
                sent = truth.records.get(seq if stamped else starts[-1] + seq, b"")
                assert sent[1 : 1 + GLOVE_N] == values.tobytes(), f"{sfx}: sample {seq} never sent"
            code, out, _ = handle("inspect", path, "--json")
            report = json.loads(out)
            assert code == 0 and any("rejected" in i for i in report["issues"]), report["issues"]
            assert any("parse error" in i for i in report["issues"])
            code, text, _ = handle("inspect", path)
            assert "INCOMPLETE" in text and "rejected" in text


LIBERTY_ITEMS = normalise_output((2, 7, 8, 9, 1))


def _liberty_frame(k: int, stations=(1, 2)) -> tuple[bytes, np.ndarray]:
    """Frame ``k`` of a binary Liberty stream (a record per station) and its positions (cm)."""
    from acq_wire.polhemus import HEADER, NO_ERROR, SYNC, record_dtype

    dtype = record_dtype(LIBERTY_ITEMS)
    rec = np.zeros(len(stations), dtype=dtype)
    pos = np.array([[10.0 + k, -5.0, 20.0 + s] for s in stations], dtype=np.float32)
    rec["i2"], rec["i7"], rec["i8"], rec["i9"] = pos, [1.0, 0.0, 0.0, 0.0], 10 * k, k
    rec["i1"] = b"\r\n"
    out = b"".join(HEADER.pack(SYNC, s, ord("C"), NO_ERROR, 0, dtype.itemsize) + rec[i].tobytes()
                   for i, s in enumerate(stations))
    return out, pos


LIBERTY_LOOKALIKE = st.binary(min_size=38, max_size=38).map(lambda b: b"LY\x01C \x00&\x00" + b)


@FUZZ
@given(st.lists(st.tuples(st.one_of(NOISE, LIBERTY_LOOKALIKE), DELAY), min_size=2, max_size=30))
def test_liberty_parser_and_checks_never_yield_a_frame_not_sent(chunks):
    dev = _driver(Liberty)
    dev.gate.start(PERIOD_NS)
    dev.active = (1, 2)
    dev.parser = BinaryParser(LIBERTY_ITEMS)
    frames = _feed(dev, [(n, _liberty_frame(k)[0], d) for k, (n, d) in enumerate(chunks)], dev._decode)
    frames += dev._decode(_liberty_frame(len(chunks))[0], 0)  # (a record is taken when the next one begins)
    poses = [f for f in frames if f.stream == "polhemus/pose"]
    assert all(np.array_equal(f.values[:2, :3], _liberty_frame(f.seq)[1]) for f in poses)
    assert len(poses) >= len(chunks) - 1
