"""The Tekscan bridge: the vendor SDK on one side, the project's frame stream on the other.

The Grip's VersaTek module is reachable only through the vendor's TekAPI SDK.
A *bridge* runs next to the SDK and turns it into a documented byte stream
(``docs/framings.md``): it implements :class:`TekscanBackend` with SDK calls
and runs :class:`BridgeServer` on a serial port, pseudo-terminal or pyserial
URL. The driver (:mod:`acq_clients.devices.tekscan`) only ever sees that
stream, so the acquisition side never links against the SDK.

Wire format: :data:`TEKSCAN_FORMAT` (sync ``A5 54``, header with element count,
CRC-16/CCITT-FALSE). Commands are ASCII lines; see :data:`COMMANDS`.

Run a bridge with a backend class of your own, on a serial port or listening
on TCP (the driver then uses ``port="socket://sdk-host:7450"``)::

    python -m acq_wire.tekscan_bridge --port /dev/ttyGS0 \\
        --backend mylab.tekapi:TekApiBackend --map grip.mp --period-us 2000
    python -m acq_wire.tekscan_bridge --listen 0.0.0.0:7450 --backend ...
"""

from __future__ import annotations

import argparse
import importlib
import select
import socket
import sys
from abc import ABC, abstractmethod
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

from acq_common.errors import BridgeError, DeviceError
from acq_wire.tekscan import (
    DEFAULT_PERIOD_US,
    DEFAULT_SENSITIVITY,
    MAX_PERIOD_US,
    MIN_PERIOD_US,
    SENSITIVITY_RANGE,
    TEKSCAN_FORMAT,
)
from formats.catalog import TEKSCAN_ELEMENTS

from .command_serving import CommandReader, CommandServer
from .framing import format_fields, split_command
from .link import SerialLink
from .streaming import SerialSimulator


@dataclass(frozen=True)
class SensorInfo:
    """One sensor the SDK enumerated."""

    sensor_id: str
    serial: str
    model: str = "Grip"
    elements: int = TEKSCAN_ELEMENTS


class TekscanBackend(ABC):
    """What an SDK-side process implements, one method per TekAPI step.

    A lab's implementation calls the vendor SDK: initialise the hardware,
    enumerate handles, claim a sensor with its map file, set the frame period
    and sensitivity, and capture frames as byte arrays (sensor columns
    concatenated, one byte per element). Raise :class:`BridgeError` on failure;
    the bridge turns it into an ``E`` reply.
    """

    @abstractmethod
    def initialize(self) -> None:
        """Initialise the SDK and hardware."""

    @abstractmethod
    def sensors(self) -> list[SensorInfo]:
        """Sensors currently connected."""

    @abstractmethod
    def claim(self, sensor_id: str, map_file: str) -> int:
        """Claim a sensor with a map file; return its number of elements."""

    @abstractmethod
    def set_period_us(self, period_us: int) -> None:
        """Frame period in microseconds."""

    @abstractmethod
    def set_sensitivity(self, level: int) -> None:
        """Sensitivity 1..40."""

    @abstractmethod
    def capture(self, t_s: float) -> bytes:
        """The next frame's element bytes.

        ``t_s`` is the bridge's schedule time of this frame (seconds since
        streaming started); hardware backends return the newest frame and may
        ignore it.
        """

    def start_capture(self) -> None:
        """Called on ``START`` (e.g. to start the SDK's acquisition)."""

    def stop_capture(self) -> None:
        """Called on ``STOP``."""

    def load_equilibration(self, path: str) -> None:
        raise BridgeError("equilibration files are not supported by this backend")

    def load_calibration(self, path: str) -> None:
        raise BridgeError("calibration files are not supported by this backend")

    def release(self) -> None:
        """Release the sensor and the SDK."""


class TcpServerLink:
    """A bridge's end of a TCP link: listens on ``host:port`` and serves one driver at a time.

    Has the :class:`~acq_wire.link.SerialLink` interface. While no driver is
    connected, frames go nowhere (like an unplugged cable); a driver that goes
    away is dropped and the next one accepted.
    """

    pty = None

    def __init__(self, host: str = "127.0.0.1", port: int = 0, *, send_timeout: float = 0.5) -> None:
        self._srv = socket.create_server((host, port))
        self.host, self.port = self._srv.getsockname()[:2]
        self.send_timeout = send_timeout
        self._conn: socket.socket | None = None

    @property
    def where(self) -> str:
        return f"socket://{self.host}:{self.port}"

    @property
    def connected(self) -> bool:
        return self._conn is not None

    def wait_readable(self, timeout: float) -> bool:
        sock = self._conn or self._srv
        try:
            ready = select.select([sock], [], [], max(timeout, 0))[0]
        except (OSError, ValueError):
            return False
        if ready and self._conn is None:
            conn, _ = self._srv.accept()
            conn.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
            conn.settimeout(self.send_timeout)
            self._conn = conn
            return False
        return bool(ready)

    def read(self) -> bytes:
        if self._conn is None:
            return b""
        try:
            data = self._conn.recv(4096)
        except OSError:
            data = b""
        if not data:
            self._drop()
        return data

    def write(self, data: bytes) -> None:
        if self._conn is None:
            return
        try:
            self._conn.sendall(data)
        except OSError:
            self._drop()

    def _drop(self) -> None:
        if self._conn is not None:
            self._conn.close()
            self._conn = None

    def close(self) -> None:
        self._drop()
        self._srv.close()


def parse_listen(text: str) -> tuple[str, int]:
    """``"host:port"`` -> ``(host, port)``."""
    host, _, port = text.rpartition(":")
    try:
        return host or "127.0.0.1", int(port)
    except ValueError:
        raise BridgeError(f"--listen {text!r}: expected host:port") from None


class BridgeServer(CommandServer, SerialSimulator):
    """Serves a :class:`TekscanBackend` as the documented frame stream on a link.

    Runs like a simulator (``start()``/``stop()``, or ``run()`` in the
    foreground): commands are answered as they arrive; while streaming, one
    data frame per period is captured from the backend and sent.
    """

    device = "tekscan"

    def __init__(
        self,
        link: SerialLink | TcpServerLink,
        backend: TekscanBackend,
        *,
        sensor_id: str | None = None,
        map_file: str = "",
        period_us: int = DEFAULT_PERIOD_US,
        sensitivity: int = DEFAULT_SENSITIVITY,
        equilibration: str = "",
        calibration: str = "",
        keep_send_times: bool = False,
        schedule: Callable[[int], float | None] | None = None,
    ) -> None:
        _check_period(period_us)
        _check_sensitivity(sensitivity)
        super().__init__(link, rate_hz=1e6 / period_us, keep_send_times=keep_send_times, schedule=schedule)
        self.backend = backend
        self.fmt = TEKSCAN_FORMAT
        self.seq = 0
        self.period_us = period_us
        self.sensitivity = sensitivity
        self.map_file = map_file
        self.equilibration = ""
        self.calibration = ""
        self.commands: list[str] = []
        self.capture_errors = 0
        self.last_capture_error = ""
        self._reader = CommandReader()
        backend.initialize()
        found = backend.sensors()
        if not found:
            raise BridgeError("tekscan bridge: the SDK found no sensor")
        sensor = next((s for s in found if s.sensor_id == sensor_id), None) if sensor_id else found[0]
        if sensor is None:
            raise BridgeError(f"tekscan bridge: no sensor {sensor_id!r}; found {[s.sensor_id for s in found]}")
        self.sensor = sensor
        self.elements = backend.claim(self.sensor.sensor_id, map_file)
        backend.set_period_us(period_us)
        backend.set_sensitivity(sensitivity)
        if equilibration:
            self._cmd_equ([equilibration])
        if calibration:
            self._cmd_cal([calibration])

    @property
    def identity(self) -> dict[str, Any]:
        return {
            "sensor": self.sensor.sensor_id,
            "serial": self.sensor.serial,
            "model": self.sensor.model,
            "map": self.map_file,
            "elements": self.elements,
            "period_us": self.period_us,
            "rate_hz": f"{1e6 / self.period_us:.6g}",
            "sensitivity": self.sensitivity,
            "equilibration": self.equilibration,
            "calibration": self.calibration,
        }

    # -- commands (CommandServer) --------------------------------------------
    def answer(self, line: str | None) -> bytes:
        try:
            return super().answer(line)
        except BridgeError as exc:
            return self.fmt.encode_error(split_command(line or "")[0], str(exc))
        except Exception as exc:  # an SDK failure must not take the bridge down: report it
            return self.fmt.encode_error(split_command(line or "")[0], f"backend failed: {type(exc).__name__}: {exc}")

    def _cmd_id(self, args: list[str]) -> str:
        return format_fields(self.identity)

    def _cmd_sensors(self, args: list[str]) -> str:
        return format_fields({"ids": ",".join(s.sensor_id for s in self.backend.sensors())})

    def _cmd_start(self, args: list[str]) -> str:
        self.seq = 0
        self.backend.start_capture()
        self.start_streaming()
        return ""

    def _cmd_stop(self, args: list[str]) -> str:
        self.stop_streaming()
        self.backend.stop_capture()
        return ""

    def _cmd_period(self, args: list[str]) -> str:
        self._set_period(_check_period(int(args[0])))
        return str(self.period_us)

    def _cmd_rate(self, args: list[str]) -> str:
        hz = float(args[0])
        if not hz > 0:
            raise ValueError(f"rate must be positive, not {args[0]}")
        self._set_period(_check_period(round(1e6 / hz)))
        return format_fields({"period_us": self.period_us, "rate_hz": f"{1e6 / self.period_us:.6g}"})

    def _cmd_sens(self, args: list[str]) -> str:
        level = _check_sensitivity(int(args[0]))
        self.backend.set_sensitivity(level)
        self.sensitivity = level
        return str(level)

    def _cmd_equ(self, args: list[str]) -> str:
        self.backend.load_equilibration(args[0])
        self.equilibration = args[0]
        return args[0]

    def _cmd_cal(self, args: list[str]) -> str:
        self.backend.load_calibration(args[0])
        self.calibration = args[0]
        return args[0]

    def _set_period(self, period_us: int) -> None:
        self.backend.set_period_us(period_us)
        self.period_us = period_us
        self.rate_hz = 1e6 / period_us
        if self.streaming:  # restart the schedule at the new rate
            self.start_streaming()
            self.backend.start_capture()

    # -- streaming ------------------------------------------------------------
    def record_seq(self, k: int) -> int:
        """The counter the last record carried (its true instant is noted under it)."""
        return self.seq - 1

    def next_record(self, t_s: float) -> bytes:
        try:
            payload = self.backend.capture(t_s)
        except Exception as exc:  # a failed capture is a lost frame (the driver sees the gap), not a dead bridge
            self.capture_errors += 1
            self.last_capture_error = f"{type(exc).__name__}: {exc}"
            self.seq += 1
            return b""
        frame = self.fmt.encode_data(self.seq, payload)
        self.seq += 1
        return frame

    def stop(self) -> None:
        super().stop()
        self.backend.release()


def _check_sensitivity(level: int) -> int:
    lo, hi = SENSITIVITY_RANGE
    if not lo <= level <= hi:
        raise ValueError(f"sensitivity must be {lo}..{hi}, not {level}")
    return level


def _check_period(period_us: int) -> int:
    if not MIN_PERIOD_US <= period_us <= MAX_PERIOD_US:
        raise ValueError(f"period must be {MIN_PERIOD_US}..{MAX_PERIOD_US} us, not {period_us}")
    return period_us


def load_backend(spec: str, **options: Any) -> TekscanBackend:
    """Instantiate ``"package.module:Class"`` with ``options``."""
    module, _, name = spec.partition(":")
    if not name:
        raise BridgeError(f"backend {spec!r}: expected 'package.module:Class'")
    try:
        cls = getattr(importlib.import_module(module), name)
    except (ImportError, AttributeError) as exc:
        raise BridgeError(f"backend {spec!r}: {exc}") from exc
    return cls(**options)


def _server(args: argparse.Namespace) -> BridgeServer:
    if args.listen:
        link: SerialLink | TcpServerLink = TcpServerLink(*parse_listen(args.listen))
    else:
        link = SerialLink(url=args.port, baudrate=args.baudrate)
    try:
        return BridgeServer(
            link,
            load_backend(args.backend),
            sensor_id=args.sensor,
            map_file=args.map,
            period_us=args.period_us,
            sensitivity=args.sensitivity,
            equilibration=args.equilibration,
            calibration=args.calibration,
        )
    except BaseException:
        link.close()
        raise


def main(argv: list[str] | None = None) -> int:
    """Run a bridge in the foreground until interrupted."""
    ap = argparse.ArgumentParser(
        prog="python -m acq_wire.tekscan_bridge", description=__doc__.split("\n")[0]
    )
    where = ap.add_mutually_exclusive_group(required=True)
    where.add_argument("--port", help="pyserial URL of the serial link to the driver's host")
    where.add_argument("--listen", help="host:port to accept the driver's TCP connection on")
    ap.add_argument("--baudrate", type=int, default=3_000_000)
    ap.add_argument("--backend", required=True, help="TekscanBackend implementation as package.module:Class")
    ap.add_argument("--sensor", default=None, help="sensor id (default: the first one found)")
    ap.add_argument("--map", default="", help="sensor map file")
    ap.add_argument("--period-us", type=int, default=DEFAULT_PERIOD_US)
    ap.add_argument("--sensitivity", type=int, default=DEFAULT_SENSITIVITY)
    ap.add_argument("--equilibration", default="")
    ap.add_argument("--calibration", default="")
    args = ap.parse_args(argv)
    try:
        server = _server(args)
    except (DeviceError, ValueError, OSError) as exc:  # serial.SerialException is an OSError
        print(f"tekscan bridge: {exc}", file=sys.stderr)
        return 1
    link = server.link
    print(f"tekscan bridge: serving {link.where}", flush=True)  # (with --listen HOST:0 this tells the port)
    try:
        server.run()
    except KeyboardInterrupt:
        pass
    finally:
        server.link.close()
        server.backend.release()
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
