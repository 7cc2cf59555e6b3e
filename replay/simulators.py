"""The table of device simulators, imported lazily, and one way to start any of them.

Every simulator class provides

- ``open(*, rate_hz=None, source=None, **link) -> simulator`` (classmethod):
  create its link (a new pseudo-terminal by default; ``url=`` for a pyserial
  URL; for CAN ``interface=``/``channel=``), not yet running;
- ``driver_config`` (dict): keyword arguments that make the device's driver
  connect to it, e.g. ``{"port": "/dev/pts/7"}`` or
  ``{"interface": "virtual", "channel": "cube"}``;
- ``transport`` (class attribute, :mod:`acq_common.transports`): its link, the
  same as its device's driver's; ``has_serial_number`` (class attribute): whether
  ``open(serial=...)`` names the simulated unit;
- ``start()``, ``stop()``, context manager; ``records_sent``; ``sent_ns``
  (wall-clock send time per record when ``keep_send_times`` is set).

``source`` is anything with ``block(stream_name, t_s) -> values`` (default:
:class:`acq_synthetic.signals.SignalSource`), so a recorded file can drive it too.
"""

from __future__ import annotations

import importlib
from typing import Any

import numpy as np

from acq_common.errors import UnknownDeviceError
from acq_common.transports import Transport, transport_of
from formats.catalog import DEFAULT_STREAMS

# catalog device name -> (module, class)
SIMULATORS: dict[str, tuple[str, str]] = {
    "tekscan": ("replay.sim_tekscan", "TekscanBridgeSimulator"),
    "cyberglove": ("replay.sim_cyberglove", "CyberGloveSimulator"),
    "polhemus": ("replay.sim_polhemus", "LibertySimulator"),
    "rubik": ("replay.sim_rubik", "RubikSimulator"),
    "sensing_can": ("replay.sim_sensing_can", "SensingCanSimulator"),
    "camera": ("replay.sim_camera", "CameraSimulator"),  # frames on a capture link (acq_wire/camera_link.py)
}


def simulator_class(device: str) -> type[Any]:
    try:
        module, cls = SIMULATORS[device]
    except KeyError:
        raise UnknownDeviceError(f"no simulator for device {device!r}; known: {', '.join(SIMULATORS)}") from None
    return getattr(importlib.import_module(module), cls)


def simulator_transport(device: str) -> Transport:
    """The link the simulator of ``device`` serves (serial, CAN, ...)."""
    return transport_of(simulator_class(device))


def devices_on(transport: Transport) -> tuple[str, ...]:
    """The simulated devices on ``transport``, in table order."""
    return tuple(d for d in SIMULATORS if simulator_transport(d) is transport)


def open_simulator(device: str, **options: Any):
    """Create (not start) the simulator of ``device``; see the module doc for options."""
    sim = simulator_class(device).open(**options)
    warm_up(sim, device)
    return sim


def warm_up(sim: Any, device: str) -> None:
    """Compute the source's first values now, not when the first record is due.

    A simulated world's first call pays its imports and its first cycle, far more than
    a later call (docs/results/observations.md); paid inside the streaming loop, it
    would hold back the first records of the first run, and a stall of the loop of over
    a second is skipped, not sent in a burst, so the run would begin late. Only
    sources that are pure functions of time are called: a recording's replay keeps its
    own order, and a simulated world (acq_synthetic.worlds) anchors its clock at its first
    call, so calling it here, long before streaming, would shift the world against
    every recorded sample (the grasp demo's labels would be wrong for most windows).
    """
    from acq_synthetic.signals import SignalSource

    if hasattr(sim, "warm_up"):  # a simulator with first work of its own (a camera's first picture)
        sim.warm_up()
        return
    source = getattr(sim, "source", None) or getattr(getattr(sim, "backend", None), "source", None)
    if isinstance(source, SignalSource):
        source.block(DEFAULT_STREAMS[device][0], np.zeros(1))
