"""The links a device is reached over, each declared once.

Every driver (``acq_clients/devices/``) and every simulator (``replay/sim_*.py``)
names its link in a class attribute ``transport``; the local lab, ``handle
simulate`` and ``handle client`` then treat a device by its transport, never by
its name. A transport says which driver options reach the link and which
``handle client`` flag carries each.

A new kind of link (the cameras over V4L2 and the LSL inlets of later work) is
one more :class:`Transport` here, added to :data:`TRANSPORTS`, with the flags its
driver options come from (``handle client`` adds and reads them from this table); its
``handle simulate`` flags go in ``replay/cli.py`` and the lab's way of hosting its
simulator in ``replay/lab.py``, next to the serial and CAN ones.
"""

from __future__ import annotations

from dataclasses import dataclass

from .errors import ConfigError


@dataclass(frozen=True)
class Transport:
    """One kind of link between a device and its client's computer.

    ``title`` names it in messages ("a CAN device");
    ``flags`` are ``(driver option, handle client flag, the flag's help)``, in
    the order the command lists them; ``required`` are the options a
    driver cannot open without; ``where`` says in words what a client reads,
    ``example`` gives values of the required options.
    """

    name: str
    title: str
    flags: tuple[tuple[str, str, str], ...]
    required: tuple[str, ...] = ()
    where: str = ""
    example: str = ""

    def flag(self, option: str) -> str | None:
        """The ``handle client`` flag of a driver option of this link (None: not a link option)."""
        return next((flag for opt, flag, _ in self.flags if opt == option), None)


SERIAL = Transport(
    "serial", "serial", (("port", "--port", "serial port as a pyserial URL (/dev/ttyUSB0, socket://host:port, ...)"),),
    required=("port",), where="a serial port", example="e.g. /dev/ttyUSB0, /dev/rfcomm0 or socket://host:port")
CAN = Transport(
    "can", "CAN", (("interface", "--can-interface", "python-can interface (socketcan, virtual, ...)"),
                   ("channel", "--can-channel", "python-can channel (vcan0, can0, ...)")),
    where="a python-can bus", example="e.g. socketcan and can0")

LSL = Transport(
    "lsl", "LSL", (("stream", "--stream", "lsl: the LSL streams to record, an LSL predicate such as "
                                          "\"name='EEG' and type='EEG'\" (docs/lsl.md)"),),
    required=("stream",), where="Lab Streaming Layer streams", example="e.g. \"name='EEG'\"")

CAMERA = Transport(
    "camera", "camera",
    (("address", "--device", "camera: the V4L2 capture device (/dev/videoN) or the tcp://HOST:PORT address "
                             "'handle simulate camera' prints (several, comma-separated: a stereo pair or RGB-D)"),
     ("format", "--format", "camera: pixel format, mjpeg (passed through as JPEG), yuyv (encoded to JPEG) or z16 "
                            "(depth, as 16-bit PNG); default mjpeg"),
     ("size", "--size", "camera: picture size WxH (default 640x480)"),
     ("fps", "--fps", "camera: frame rate (default 30)")),
    required=("address",), where="a V4L2 capture device", example="e.g. /dev/video0")

# name -> transport
TRANSPORTS: dict[str, Transport] = {t.name: t for t in (SERIAL, CAN, LSL, CAMERA)}


def missing_link(transport: Transport, device: str, config: dict) -> str | None:
    """What a driver configuration lacks to reach its link, in words (None: nothing)."""
    missing = [option for option in transport.required if not config.get(option)]
    if not missing:
        return None
    flags = " and ".join(transport.flag(option) or option for option in missing)
    return (f"the {device} client reads {transport.where}: give {flags} ({transport.example}) or "
            f"{' and '.join(missing)} in the [device] table of the config")


def transport_of(cls: type) -> Transport:
    """The transport a driver or simulator class declares, with a clear error when it declares none."""
    transport = getattr(cls, "transport", None)
    if not isinstance(transport, Transport):
        raise ConfigError(f"{cls.__module__}.{cls.__qualname__} declares no transport "
                          f"(a class attribute transport = one of {', '.join(TRANSPORTS)})")
    return transport


def link_argv(driver_config: dict, transport: Transport) -> list[str]:
    """``handle client`` arguments for a driver configuration: link flags, then ``--option KEY=VALUE``."""
    argv: list[str] = []
    for key, value in driver_config.items():
        flag = transport.flag(key)
        argv += [flag, str(value)] if flag else ["--option", f"{key}={value}"]
    return argv
