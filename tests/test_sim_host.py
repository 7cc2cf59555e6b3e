"""A simulator in a process of its own (replay.sim_host): the real driver reads it over its pty,
a recorded source travels to it whole, and failures are clear errors."""

from __future__ import annotations

import os

import numpy as np
import pytest

from acq_clients.devices.cyberglove import CyberGlove
from acq_common.errors import SimHostError
from acq_synthetic.signals import SignalSource
from formats.meta import Header
from formats.recording import Recording, StreamData
from replay.recorded import RecordedSource
from replay.sim_host import SimProcess
from tests.support.devices import read_until


@pytest.fixture
def hosts(tmp_path):
    started: list[SimProcess] = []

    def make(device: str, **options) -> SimProcess:
        sim = SimProcess(device, options, log_path=str(tmp_path / f"{device}-{len(started)}.log"))
        started.append(sim)
        return sim

    yield make
    for sim in started:
        sim.stop()


def read_joints(dev: CyberGlove, n: int) -> list:
    frames = read_until(dev, lambda fs: sum(f.stream == "cyberglove/joints" for f in fs) >= n)
    return [f for f in frames if f.stream == "cyberglove/joints"][:n]  # a read may bring more


def test_the_driver_reads_a_simulator_in_another_process(hosts):
    sim = hosts("cyberglove", rate_hz=100.0)
    assert sim.process.pid != os.getpid() and sim.process.poll() is None
    with CyberGlove(**sim.driver_config) as dev:
        dev.start()
        frames = read_joints(dev, 20)
    assert len(frames) == 20
    assert sim.records_sent >= 20
    sim.stop()
    assert sim.process.returncode == 0


def _glove_recording(n: int = 40) -> Recording:
    t_s = np.arange(n) / 100.0 + np.random.default_rng(5).uniform(0, 2e-3, n)  # recorded jitter
    t_ns = 1_700_000_000_000_000_000 + np.rint(t_s * 1e9).astype(np.int64)
    name = "cyberglove/joints"
    streams = {name: StreamData(name, t_ns, np.arange(n), SignalSource("cyberglove", seed=3).block(name, t_s))}
    return Recording("glove.mcap", "mcap", Header(device="cyberglove", streams=[name]), streams=streams)


def test_a_recorded_source_is_replayed_value_for_value(hosts):
    rec = _glove_recording()
    source = RecordedSource(rec)
    sim = hosts("cyberglove", source=source, schedule=source.schedule)
    with CyberGlove(**sim.driver_config) as dev:
        dev.start()
        frames = read_joints(dev, len(source))
    want = rec.streams["cyberglove/joints"].values
    assert len(frames) == len(want)
    assert np.array_equal(np.stack([f.values for f in frames]), want)


def test_bad_options_fail_with_the_simulators_own_message(hosts):
    with pytest.raises(SimHostError, match=r"cyberglove simulator: TypeError: .*no_such_option"):
        hosts("cyberglove", no_such_option=1)


def test_a_source_that_cannot_travel_is_a_clear_error(hosts):
    class Local:  # defined in a function: pickle cannot name it
        def block(self, name, t_s):
            return np.zeros((len(t_s), 22))

    with pytest.raises(SimHostError, match=r"cyberglove simulator: its options .* cannot be sent"):
        hosts("cyberglove", source=Local())


def test_a_simulator_process_that_dies_is_reported_with_its_log(hosts):
    sim = hosts("cyberglove")
    sim.process.kill()
    sim.process.wait()
    with pytest.raises(SimHostError, match=r"cyberglove simulator process (is gone|exited with -9)"):
        sim.records_sent


def test_closing_its_input_ends_the_process(hosts):
    sim = hosts("polhemus")
    sim.process.stdin.close()
    assert sim.process.wait(timeout=10) == 0
