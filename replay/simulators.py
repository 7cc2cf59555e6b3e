"""The table of device simulators, imported lazily, and one way to start any of them.

Every simulator class provides

- ``open(*, rate_hz=None, source=None, **link) -> simulator`` (classmethod):
  create its link (a new pseudo-terminal by default; ``url=`` for a pyserial
  URL; for CAN ``interface=``/``channel=``), not yet running;
- ``driver_config`` (dict): keyword arguments that make the device's driver
  connect to it, e.g. ``{"port": "/dev/pts/7"}`` or
  ``{"interface": "virtual", "channel": "cube"}``;
- ``start()``, ``stop()``, context manager; ``records_sent``; ``sent_ns``
  (wall-clock send time per record when ``keep_send_times`` is set).

``source`` is anything with ``block(stream_name, t_s) -> values`` (default:
:class:`synthetic.signals.SignalSource`), so a recorded file can drive it too.
"""

from __future__ import annotations

import importlib
from typing import Any

from acq_common.errors import UnknownDeviceError

# catalog device name -> (module, class)
SIMULATORS: dict[str, tuple[str, str]] = {
    "tekscan": ("replay.sim_tekscan", "TekscanBridgeSimulator"),
    "cyberglove": ("replay.sim_cyberglove", "CyberGloveSimulator"),
    "polhemus": ("replay.sim_polhemus", "LibertySimulator"),
    "rubik": ("replay.sim_rubik", "RubikSimulator"),
    "sensing_can": ("replay.sim_sensing_can", "SensingCanSimulator"),
}


def simulator_class(device: str) -> type:
    try:
        module, cls = SIMULATORS[device]
    except KeyError:
        raise UnknownDeviceError(f"no simulator for device {device!r}; known: {', '.join(SIMULATORS)}") from None
    return getattr(importlib.import_module(module), cls)


def open_simulator(device: str, **options: Any):
    """Create (not start) the simulator of ``device``; see the module doc for options."""
    return simulator_class(device).open(**options)
