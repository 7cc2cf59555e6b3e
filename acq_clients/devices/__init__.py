"""Device drivers, one module per device, listed in one table and imported lazily
(like python-can's interface table), so that a client only imports what it drives.

Each driver class declares its link in ``transport`` (:mod:`acq_common.transports`);
:func:`driver_transport` reads it."""

from __future__ import annotations

import importlib

from acq_common.errors import (
    DeviceDisconnected,
    DeviceError,
    DeviceOpenError,
    DeviceReplyError,
    DeviceTimeout,
    UnknownDeviceError,
)
from acq_common.transports import Transport, transport_of

from .base import Device, DeviceState, DeviceStats

# catalog device name -> (module, class)
DRIVERS: dict[str, tuple[str, str]] = {
    "tekscan": ("acq_clients.devices.tekscan", "TekscanGrip"),
    "cyberglove": ("acq_clients.devices.cyberglove", "CyberGlove"),
    "polhemus": ("acq_clients.devices.polhemus", "Liberty"),
    "rubik": ("acq_clients.devices.rubik", "RubikCube"),
    "sensing_can": ("acq_clients.devices.sensing_can", "SensingCan"),
    "lsl": ("acq_clients.devices.lsl", "LslStreams"),
    "camera": ("acq_clients.devices.camera", "Camera"),  # encoded frames (formats.catalog ENCODED_STREAMS)
}


def driver_class(device: str) -> type[Device]:
    """The driver class for a catalog device name."""
    try:
        module, cls = DRIVERS[device]
    except KeyError:
        raise UnknownDeviceError(f"no driver for device {device!r}; known: {', '.join(DRIVERS)}") from None
    return getattr(importlib.import_module(module), cls)


def driver_transport(device: str) -> Transport:
    """The link the driver of ``device`` reads (serial, CAN, ...)."""
    return transport_of(driver_class(device))


def open_device(device: str, **config) -> Device:
    """Create and open the driver for ``device`` with its configuration."""
    dev = driver_class(device)(**config)
    dev.open()
    return dev


__all__ = [
    "DRIVERS", "driver_class", "driver_transport", "open_device", "Device", "DeviceState", "DeviceStats",
    "DeviceError", "UnknownDeviceError", "DeviceOpenError", "DeviceDisconnected",
    "DeviceTimeout", "DeviceReplyError",
]
