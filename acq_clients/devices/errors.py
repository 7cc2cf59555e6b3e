"""Device errors: one branch of the project's exception tree."""

from formats.errors import HandleError


class DeviceError(HandleError):
    """Anything a device or its driver reports as wrong."""


class UnknownDeviceError(DeviceError):
    """A device name that no driver is registered for."""


class DeviceOpenError(DeviceError):
    """The port, bus or SDK bridge could not be opened."""


class DeviceDisconnected(DeviceError):
    """The device went away (pty closed, port unplugged, bus down)."""


class DeviceTimeout(DeviceError):
    """The device did not answer a command in time."""


class DeviceReplyError(DeviceError):
    """The device answered a command with an error code."""
