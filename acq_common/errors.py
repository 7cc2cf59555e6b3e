"""The project's exception tree, all of it, in one place.

Every error raised on purpose derives from :class:`HandleError`, so a caller can
catch the whole family with one clause. Where a standard exception says the same
thing, it is mixed in (a device that does not answer is a ``TimeoutError``, a bad
option a ``ValueError``), so code that knows nothing of this project still
catches the right thing. Branches, in layer order: formats, devices and their
protocols, clients, wire protocol and configuration, coordinator, importers,
models, simulation and replay.
"""

from __future__ import annotations


class HandleError(Exception):
    """Root of every handle-acq error."""


class UnknownStreamError(HandleError, KeyError):
    """A device or stream name that the catalog does not know."""

    def __str__(self) -> str:  # KeyError would quote the message
        return str(self.args[0]) if self.args else ""


class FormatError(HandleError):
    """A recording file that cannot be read or written as asked."""


class UnknownFormatError(FormatError):
    """The file's format could not be recognised from content or suffix."""


class CorruptRecordingError(FormatError):
    """A recording with damaged content.

    ``path`` names the file and ``position`` says where (a byte offset, or a
    line number for XML, as ``where`` describes).
    """

    def __init__(self, message: str, *, path: str = "", position: int | None = None, where: str = "byte") -> None:
        self.path = str(path)
        self.position = position
        self.where = where
        loc = f" at {where} {position}" if position is not None else ""
        super().__init__(f"{self.path}{loc}: {message}" if self.path else message)


class TruncatedRecordingError(CorruptRecordingError):
    """A recording that ends before its footer/summary (for example after a crash)."""


class ChunkError(FormatError, ValueError):
    """A chunk whose content cannot be decoded."""


class RecordError(FormatError, ValueError):
    """A record body that does not parse (the caller adds file and offset)."""


class DeviceError(HandleError):
    """Anything a device or its driver reports as wrong."""


class UnknownDeviceError(DeviceError):
    """A device name that no driver is registered for."""


class DeviceOpenError(DeviceError):
    """The port, bus or SDK bridge could not be opened."""


class DeviceDisconnected(DeviceError, ConnectionError):
    """The device went away (pty closed, port unplugged, bus down)."""


class DeviceRefused(DeviceOpenError):
    """A different unit answered where the client's device was (another serial number, firmware ...)."""


class DeviceTimeout(DeviceError, TimeoutError):
    """The device did not answer a command in time."""


class DeviceReplyError(DeviceError):
    """The device answered a command with an error code."""


class GloveConfigError(DeviceError, ValueError):
    """Driver options the glove cannot be set to."""


class DeviceOptionError(DeviceError, ValueError):
    """An ``--option`` that is not ``KEY=VALUE``."""


class LibertyConfigError(DeviceError, ValueError):
    """Driver options the tracker cannot be set to."""


class CubeLayoutError(DeviceError):
    """The DBC cannot be read or does not describe the cube's catalog streams."""


class UnsafeInterfaceError(DeviceOpenError):
    """A python-can interface this project refuses to use (it sends over a network)."""


class MalformedFrame(DeviceError):
    """A CAN frame the cube's DBC does not allow (raised and counted internally)."""


class BridgeError(DeviceError):
    """The SDK side of the bridge refused or failed an operation."""


class ClockSyncError(HandleError):
    """No usable probe in a burst."""


class RecorderError(HandleError):
    """A run's files cannot be created or written."""


class ProtocolError(HandleError):
    """A message that is malformed, too large, of another version, or names something unsafe."""


class RemoteError(HandleError):
    """The other side answered with an error (its message is the text)."""

    key: str  # the key and the op of the request (set by acq_common.messages)
    op: str


class NoReplyError(HandleError, TimeoutError):
    """Nobody answered within the timeout (the peer is gone or not started)."""

    key: str  # the key and the op of the request (set by acq_common.messages)
    op: str


class RefusedError(NoReplyError):
    """No answer at once: the lab's access control dropped the request, or nobody serves that key.

    Zenoh's access control refuses silently: a refused query ends at once,
    with no reply, instead of waiting for its timeout.
    """


class ConfigError(HandleError, ValueError):
    """A configuration file or option that cannot be used."""


class AccessError(ConfigError):
    """A roles file that cannot be read or used."""


class CredentialError(ConfigError):
    """A credential (CA, certificate, password file) that cannot be made, read or used."""


class CoordinatorError(HandleError):
    """An operator request that cannot be carried out (no clients, no run, ...)."""


class TransferRefused(ProtocolError):
    """A client sent something other than what its own file list promised."""


class SessionError(HandleError):
    """The session manifest cannot be read, written or changed as asked."""


class AlignmentError(HandleError, ValueError):
    """Times that cannot be put on one time base: a recording without usable clock
    records for the coordinator timebase, or two streams with no overlap or
    unsorted times."""


class ModelError(HandleError):
    """A model cannot be trained, loaded or applied as asked."""


class IncompleteRunError(ModelError):
    """A recording that does not hold its whole run was given to a model (see --allow-incomplete)."""


class ModelFileError(ModelError):
    """A model, table or parameter file that is missing, malformed or of the wrong kind."""


class NotEnoughDataError(ModelError):
    """Too little data for the step (no windows, no contact, too few presses)."""


class NoContactError(NotEnoughDataError):
    """The tactile pad never touched anything, so there is no press to fit."""


class FitError(ModelError):
    """A least-squares fit with a degenerate design (too few or identical points)."""


class SingularCovarianceError(ModelError):
    """A Gaussian whose covariance stays singular after regularisation."""


class SimulateError(HandleError):
    """Options that do not fit the chosen simulator."""


class LabError(HandleError):
    """The local lab could not be brought up or run as asked."""


class ReplayError(HandleError):
    """A recording that cannot be replayed as asked."""


class SimHostError(HandleError):
    """A simulator process did not start or stopped answering."""


class ExperimentError(ConfigError):
    """An experiment protocol that cannot be used, or a plan that cannot be followed."""


class LabelError(HandleError, ValueError):
    """A labels file that cannot be read, or a label change that is refused."""


class MissingExtraError(HandleError, ImportError):
    """A command needs an optional dependency that this installation lacks.

    ``extra`` names the ``pip install 'handle-acq[EXTRA]'`` group that brings it.
    """

    def __init__(self, message: str, *, extra: str) -> None:
        self.extra = extra
        super().__init__(message)
