"""The simulator base over a real pseudo-terminal: commands, fixed-rate and scheduled streaming."""

import time

import pytest
import serial

from acq_wire.link import SerialLink
from acq_wire.pty import PtyLink
from acq_wire.streaming import SerialSimulator


class Counter(SerialSimulator):
    """Answers 'ping' with 'pong'; 'go' starts streaming numbered lines."""

    device = "test"

    def on_bytes(self, data: bytes) -> None:
        if b"ping" in data:
            self.send(b"pong\n")
        if b"halt" in data:
            self.stop_streaming()
        if b"go" in data:
            self.start_streaming()

    n = 0  # records built (records_sent counts them once written, several at a time when late)

    def next_record(self, t_s: float) -> bytes:
        self.n += 1
        return f"{self.n - 1} {t_s:.6f}\n".encode()


def _port(sim):
    return serial.serial_for_url(sim.link.where, timeout=2)


def test_commands_and_fixed_rate_stream():
    with Counter(SerialLink(pty=PtyLink()), rate_hz=200, keep_send_times=True) as sim, _port(sim) as port:
        port.write(b"ping")
        assert port.readline() == b"pong\n"
        port.write(b"go")
        lines = [port.readline().split() for _ in range(100)]
    assert [int(n) for n, _ in lines] == list(range(100))
    times = [float(t) for _, t in lines]
    assert times[:3] == [0.0, 0.005, 0.01]
    span = (sim.sent_ns[99] - sim.sent_ns[0]) / 1e9
    assert 0.99 * 99 / 200 <= span < 99 / 200 + 0.25  # the absolute schedule keeps the rate


def test_explicit_schedule_is_followed_then_streaming_ends():
    times = [0.0, 0.01, 0.05, 0.06]
    sched = lambda k: times[k] if k < len(times) else None  # noqa: E731
    with Counter(SerialLink(pty=PtyLink()), rate_hz=1, schedule=sched, keep_send_times=True,
                 keep_truth=True) as sim, _port(sim) as port:
        port.write(b"go")
        got = [float(port.readline().split()[1]) for _ in times]
        deadline = time.monotonic() + 2
        while sim.streaming and time.monotonic() < deadline:
            port.read(1)  # wait on the port: nothing more may come
    assert got == times
    assert not sim.streaming and sim.records_sent == len(times)
    # The pause in the schedule is real: each record falls due at its scheduled time (the
    # device's clock), and none is written before it is due. (The gap between two writes is
    # no measure of it: a busy host writes the record before the pause late, the one after it
    # on time, and the gap shrinks.)
    due = [t for _, t in sim.truth]
    # (the truth is the monotonic due instant on the wall clock: converted within microseconds)
    assert [(t - due[0]) / 1e9 for t in due] == pytest.approx(times, abs=1e-5)
    assert all(sent >= t for sent, t in zip(sim.sent_ns, due))


def test_a_recorded_schedule_restarted_part_way_goes_on_and_never_repeats():
    # A driver that lost its device stops and restarts the stream: a replay then goes on with the
    # slot due now (what fell due meanwhile is missed, as from a device that was off), never from
    # the recording's beginning again (which duplicated samples and kept a replayed run going).
    n = 200
    sched = lambda k: k * 0.01 if k < n else None  # noqa: E731
    with Counter(SerialLink(pty=PtyLink()), rate_hz=100, schedule=sched) as sim, _port(sim) as port:
        sim.anchor = time.monotonic()
        port.write(b"go")
        first = [float(port.readline().split()[1]) for _ in range(20)]
        port.write(b"halt")
        port.timeout = 0.3
        port.read(100_000)  # what was on its way, then 0.3 s of silence
        restarted_at = time.monotonic() - sim.anchor
        port.timeout = 2
        port.write(b"go")
        rest = [float(port.readline().split()[1]) for _ in range(5)]
        deadline = time.monotonic() + 5
        while sim.streaming and time.monotonic() < deadline:
            port.read(1000)
    assert first == [k * 0.01 for k in range(20)]
    assert rest[0] >= restarted_at - 0.011 and rest[0] > 0.2  # the slot due at the restart, not slot 0
    assert all(b - a == pytest.approx(0.01) for a, b in zip(rest, rest[1:]))
    assert sim.records_missed > 20 and sim.slots_done == sim.records_sent + sim.records_missed == n


def test_closing_the_pty_makes_the_port_vanish():
    link = PtyLink()
    with serial.serial_for_url(link.slave_path, timeout=0.2) as port:
        link.close()
        with pytest.raises(serial.SerialException, match="disconnected"):
            port.read(1)


class Wide(Counter):
    """Numbered lines padded to 200 bytes: a pty whose reader is away fills in a second or so."""

    def next_record(self, t_s: float) -> bytes:
        return super().next_record(t_s).rstrip(b"\n").ljust(199) + b"\n"


def test_a_reader_that_is_behind_loses_nothing():
    # nobody reads until the pty is full and the simulator keeps records back: a device's port
    # hands its backlog over when the host takes it, every record in order
    from replay.processes import wait_until

    with Wide(SerialLink(pty=PtyLink()), rate_hz=5000) as sim, _port(sim) as port:
        port.write(b"go")
        wait_until(lambda: sim.link.pending > 50_000, 20, "a backlog in the simulator")
        assert sim.records_sent < sim.n  # what the pty has not taken is not sent yet
        lines = [port.readline() for _ in range(sim.n + 200)]
    assert [int(line.split()[0]) for line in lines] == list(range(len(lines)))
    assert sim.link.dropped == 0


def test_a_simulator_nobody_asks_how_much_it_sent_keeps_its_bookkeeping_small():
    """What the link has taken is counted as it goes, asked or not: a simulator serving for hours
    (a soak, a lab's demo) holds marks only for the records still waiting in its link."""
    from replay.processes import wait_until

    with Counter(SerialLink(pty=PtyLink()), rate_hz=2000) as sim, _port(sim) as port:
        port.write(b"go")
        got = 0
        while got < 2000:
            got += port.read(max(1, port.in_waiting)).count(b"\n")
        wait_until(lambda: sim.link.pending == 0, 5, "the link emptied")
        assert len(sim._marks) <= 2, len(sim._marks)
        assert sim.records_sent >= 2000


def test_a_link_written_from_several_threads_keeps_every_byte_in_order():
    # Replies, records and injected faults reach one link from different threads while its
    # backlog is being handed to the pty: every byte arrives, each writer's bytes in order.
    import threading

    link = SerialLink(pty=PtyLink())
    writers, per_writer, size = 4, 1500, 200
    errors: list[BaseException] = []

    def write(w: int) -> None:
        try:
            for i in range(per_writer):
                link.write(bytes([65 + w]) * (size - 1) + b"\n")
        except BaseException as exc:  # noqa: BLE001 - reported below
            errors.append(exc)

    threads = [threading.Thread(target=write, args=(w,)) for w in range(writers)]
    with serial.serial_for_url(link.where, timeout=2) as port:
        for t in threads:
            t.start()
        got = bytearray()
        deadline = time.monotonic() + 30
        while len(got) < writers * per_writer * size and time.monotonic() < deadline:
            link.wait_readable(0.001)  # the simulator's loop hands the backlog over
            got += port.read(port.in_waiting or 1) if port.in_waiting else b""
        for t in threads:
            t.join()
    link.close()
    assert not errors, errors[0]
    assert link.dropped == 0
    joined = bytes(got)
    assert len(joined) == writers * per_writer * size
    for w in range(writers):
        assert joined.count(bytes([65 + w]) * (size - 1) + b"\n") == per_writer


def test_a_group_serves_many_simulators_from_one_thread_on_one_grid():
    """A benchmark's hundreds of simulated devices: one thread waits on all their ptys, and each
    stream starts on the group's grid, so that those at one rate send at the same instants."""
    import threading

    from acq_wire.streaming import SimulatorGroup

    period_ns = 10_000_000
    sims = [Counter(SerialLink(pty=PtyLink()), rate_hz=1e9 / period_ns, keep_truth=True) for _ in range(3)]
    group = SimulatorGroup(sims).start()
    ports = [_port(s) for s in sims]
    try:
        names = [t.name for t in threading.enumerate()]
        assert names.count("sim-group") == 1 and not [n for n in names if n.startswith("sim-test")], names
        for port in ports:
            port.write(b"ping")
            assert port.readline() == b"pong\n"
        for port in ports:  # started one after the other, at instants of their own
            port.write(b"go")
            assert port.readline().split()[0] == b"0"
        for port in ports:
            numbers = [int(port.readline().split()[0]) for _ in range(20)]
            assert numbers == list(range(1, 21))  # every record, in order
        phases = [s.truth[0][1] % period_ns for s in sims]  # each first record's instant, within a period
        spread = max((p - phases[0] + period_ns // 2) % period_ns - period_ns // 2 for p in phases) - \
            min((p - phases[0] + period_ns // 2) % period_ns - period_ns // 2 for p in phases)
        assert spread < 100_000, phases  # one grid: the same phase (to the clock readings' jitter)
    finally:
        group.stop()
        for port in ports:
            port.close()
    assert "sim-group" not in [t.name for t in threading.enumerate()]
