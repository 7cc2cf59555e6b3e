"""Device identity on real ptys: what each driver reads of the unit goes into ``info``; after a
reconnect another unit is refused (an event with both identities) unless the driver accepts it."""

from __future__ import annotations

import os
import time

import pytest

from acq_clients.devices import driver_class
from acq_clients.devices.base import DeviceState
from replay.simulators import open_simulator
from tests.support.devices import read_until

CASES = {  # device -> (simulator options of another unit, the info field that tells them apart)
    "polhemus": ({"serial": "SIM-0002"}, "identity"),
    "cyberglove": ({"serial": "SIM-0002"}, "identity"),
    "sensing_can": ({"serial": "SIM-CAN-0002"}, "serial"),
}


@pytest.fixture
def port(tmp_path):
    """A stable port path (a symlink, like /dev/serial/by-id/...) and the simulators behind it."""
    path = str(tmp_path / "ttyDEV")
    sims = []

    def plug(device, **options):
        sim = open_simulator(device, **options).start()
        sims.append(sim)
        if os.path.lexists(path):
            os.remove(path)
        os.symlink(sim.driver_config["port"], path)
        return sim

    def unplug():
        os.remove(path)
        sims[-1].stop()

    try:
        yield path, plug, unplug
    finally:
        for s in sims:
            s.stop()


def _reconnect(dev, timeout=10.0):
    """Read until the driver has tried to reopen the port (state no longer decided by the old link)."""
    return read_until(dev, lambda fr: dev.state != DeviceState.LOST or dev.stats.last_error.endswith(
        "--accept-other-device to record it)"), timeout)


@pytest.mark.parametrize("device", sorted(CASES))
def test_another_unit_after_a_reconnect_is_refused(device, port):
    path, plug, unplug = port
    other, key = CASES[device]
    plug(device)
    dev = driver_class(device)(port=path)
    try:
        dev.open()
        mine = dev.identity()
        assert mine and key in mine, dev.info
        dev.start()
        assert read_until(dev, lambda fr: len(fr) > 20)
        unplug()
        read_until(dev, lambda fr: dev.state == DeviceState.LOST, 10)
        assert dev.state == DeviceState.LOST
        plug(device, **other)
        _reconnect(dev)
        assert dev.state == DeviceState.LOST and "different unit" in dev.stats.last_error
        events = dev.pop_events()
        assert [e["kind"] for e in events] == ["device_lost", "device_refused"]
        assert events[1]["detail"] == {"expected": mine, "found": events[1]["detail"]["found"]}
        assert events[1]["detail"]["found"][key] != mine[key]
        assert not dev.read(0.2)  # nothing of the other unit is taken
        plug(device)  # the right one is back
        frames = read_until(dev, lambda fr: len(fr) > 5, 10)
        assert dev.state == DeviceState.STREAMING and frames
        assert [e["kind"] for e in dev.pop_events()] == ["device_reconnected"]
    finally:
        dev.close()


def test_another_unit_is_taken_when_accepted(port):
    path, plug, unplug = port
    plug("polhemus")
    dev = driver_class("polhemus")(port=path, accept_other_device=True)
    try:
        dev.open()
        dev.start()
        assert read_until(dev, lambda fr: len(fr) > 20)
        unplug()
        read_until(dev, lambda fr: dev.state == DeviceState.LOST, 10)
        plug("polhemus", serial="SIM-0002")
        assert read_until(dev, lambda fr: len(fr) > 5, 10)
        assert "SIM-0002" in dev.identity()["identity"]
        assert [e["kind"] for e in dev.pop_events()] == ["device_lost", "device_replaced", "device_reconnected"]
    finally:
        dev.close()


def test_a_driver_reopening_a_recycled_port_does_not_take_another_drivers_frames(port):
    """A pty's number (like a USB adapter's name) may be given to another device once the first went
    away; a driver still reopening it every second must not share it with the driver now reading it."""
    path, plug, unplug = port
    plug("tekscan")
    stale = driver_class("tekscan")(port=path)
    stale.open()
    stale.start()
    assert read_until(stale, lambda fr: len(fr) > 20)
    unplug()
    read_until(stale, lambda fr: stale.state == DeviceState.LOST, 10)
    other = open_simulator("tekscan").start()
    try:
        owner = driver_class("tekscan")(port=other.driver_config["port"])
        owner.open()
        owner.start()
        os.symlink(other.driver_config["port"], path)  # the old name now leads to the other device
        frames = []
        deadline = time.monotonic() + 3.0
        while time.monotonic() < deadline:
            stale.read(0.02)  # keeps trying to reopen its port, as a lost client does
            frames += owner.read(0.02)
        assert stale.state == DeviceState.LOST and "lock" in stale.stats.last_error, stale.stats.last_error
        assert owner.stats.dropped == 0 and len(frames) >= 0.9 * 3.0 * 500, (len(frames), owner.stats.dropped)
        owner.close()
    finally:
        stale.close()
        other.stop()
