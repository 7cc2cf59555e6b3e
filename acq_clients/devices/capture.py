"""Capture backends of the camera driver: a V4L2 device (linuxpy), or the simulated
camera's capture link (acq_wire/camera_link.py). Both give the same buffers: the
camera's timestamp (ns of its clock), its sequence number, its flags, the bytes."""

from __future__ import annotations

import errno
import glob
import json
import os
import select
import socket
from dataclasses import dataclass
from typing import Any

from acq_common.errors import DeviceDisconnected, DeviceOpenError, DeviceOptionError
from acq_wire.camera_link import (
    FLAG_TSTAMP_SOE,
    MAX_LINE,
    BufferParser,
    json_line,
    parse_address,
)

FOURCC = {"mjpeg": "MJPG", "yuyv": "YUYV", "z16": "Z16 "}
V4L2_TSTAMP_SRC_SOE = 0x10000
BUFFERS = 4  # V4L2 buffers queued: a read may lag the camera this many frames before one is dropped
CONNECT_TIMEOUT_S = 2.0


@dataclass(slots=True)
class RawBuffer:
    timestamp_ns: int  # the camera's clock (V4L2: CLOCK_MONOTONIC of the capturing kernel)
    sequence: int
    soe: bool  # stamped at start of exposure (else at end of readout)
    data: bytes


@dataclass(frozen=True)
class CaptureFormat:
    format: str  # mjpeg | yuyv | z16
    width: int
    height: int
    fps: float


class SocketCapture:
    """The simulated camera at ``tcp://HOST:PORT``."""

    def __init__(self, address: str, fmt: CaptureFormat) -> None:
        self.host_port = parse_address(address)
        self.fmt = fmt
        self.info: dict[str, str] = {}
        self._sock: socket.socket | None = None
        self._parser = BufferParser()

    def _connect(self, stream: bool) -> tuple[socket.socket, bytes]:
        try:
            sock = socket.create_connection(self.host_port, timeout=CONNECT_TIMEOUT_S)
            sock.sendall(json_line({"format": self.fmt.format, "width": self.fmt.width, "height": self.fmt.height,
                                    "fps": self.fmt.fps, "stream": stream}))
            got = b""
            while b"\n" not in got and len(got) < MAX_LINE:
                chunk = sock.recv(65536)
                if not chunk:
                    raise OSError(errno.ECONNRESET, "the camera closed the link")
                got += chunk
        except OSError as exc:
            raise DeviceOpenError(f"camera: cannot open {self.host_port[0]}:{self.host_port[1]}: "
                                  f"{exc.strerror or exc}") from exc
        line, _, rest = got.partition(b"\n")
        reply = json.loads(line)
        if "error" in reply:
            sock.close()
            raise DeviceOptionError(f"camera: {reply['error']}")
        self.info = {k: str(reply[k]) for k in ("driver", "card", "bus", "serial") if k in reply}
        return sock, rest

    def open(self) -> None:
        sock, _ = self._connect(stream=False)
        sock.close()

    def start(self) -> None:
        self._sock, rest = self._connect(stream=True)
        self._sock.settimeout(None)
        self._parser = BufferParser()
        self._pending = self._parser.feed(rest)

    def read(self, timeout: float) -> list[RawBuffer]:
        out, self._pending = self._pending, []
        sock = self._sock
        if sock is None:
            return []
        while True:
            ready = select.select([sock], [], [], 0 if out else timeout)[0]
            if not ready:
                break
            try:
                data = sock.recv(1 << 20)
            except OSError as exc:
                raise DeviceDisconnected(f"camera: the link broke: {exc}") from exc
            if not data:
                raise DeviceDisconnected("camera: the link closed (camera gone)")
            out += self._parser.feed(data)
            if out:
                break
        return [RawBuffer(ts, seq, bool(flags & FLAG_TSTAMP_SOE), data) for ts, seq, flags, data in out]

    def fileno(self) -> int:
        return self._sock.fileno() if self._sock is not None else -1

    def stop(self) -> None:
        if self._sock is not None:
            self._sock.close()
            self._sock = None

    def close(self) -> None:
        self.stop()

    def alive(self) -> bool:
        return True


class V4L2Capture:
    """A V4L2 capture device (``/dev/videoN``) through linuxpy: memory-mapped buffers, non-blocking."""

    def __init__(self, path: str, fmt: CaptureFormat) -> None:
        self.path = path
        self.fmt = fmt
        self.info: dict[str, str] = {}
        self._dev: Any = None
        self._cap: Any = None
        self._into = bytearray()

    def open(self) -> None:
        from linuxpy.video.device import BufferType, Device, VideoCapture

        try:
            dev = Device(self.path, blocking=False)
            dev.open()
        except OSError as exc:
            raise DeviceOpenError(f"camera: cannot open {self.path}: {exc.strerror or exc}") from exc
        self._dev = dev
        try:
            info = dev.info
            self.info = {"driver": info.driver, "card": info.card, "bus": info.bus_info}
            serial = _sysfs_serial(self.path)
            if serial:
                self.info["serial"] = serial
            cap = VideoCapture(dev, size=BUFFERS)
            cap.set_format(self.fmt.width, self.fmt.height, FOURCC[self.fmt.format])
            got = dev.get_format(BufferType.VIDEO_CAPTURE)
            if (got.width, got.height, got.pixel_format.name) != (self.fmt.width, self.fmt.height,
                                                                 FOURCC[self.fmt.format].strip().replace("MJPG", "MJPEG")):
                raise DeviceOptionError(f"camera: {self.path} gives {got.width}x{got.height} {got.pixel_format.name}, "
                                        f"not {self.fmt.width}x{self.fmt.height} {self.fmt.format}")
            cap.set_fps(self.fmt.fps)
            self._cap = cap
            self._into = bytearray(max(int(got.size), 1))
        except BaseException:
            self.close()
            raise

    def start(self) -> None:
        try:
            self._cap.open()
        except OSError as exc:
            raise DeviceOpenError(f"camera: cannot start streaming on {self.path}: {exc}") from exc

    def read(self, timeout: float) -> list[RawBuffer]:
        out: list[RawBuffer] = []
        try:
            if not select.select([self._dev.fileno()], [], [], timeout)[0]:
                return out
            while True:
                try:
                    data, buff = self._cap.buffer.raw_grab(self._into)
                except BlockingIOError:
                    break
                ts = buff.timestamp.secs * 1_000_000_000 + buff.timestamp.usecs * 1000
                out.append(RawBuffer(ts, int(buff.sequence), bool(buff.flags & V4L2_TSTAMP_SRC_SOE), bytes(data)))
        except OSError as exc:
            if exc.errno in (errno.EAGAIN,):
                return out
            raise DeviceDisconnected(f"camera: {self.path}: {exc.strerror or exc}") from exc
        return out

    def stop(self) -> None:
        """STREAMOFF and release the buffers; their memory maps are unmapped even when the node
        is gone (an ioctl then fails): a map left open keeps the device, and its driver, in use."""
        cap = self._cap
        source = None if cap is None else cap.buffer
        if source is None:
            return
        try:
            cap.close()
        except (OSError, ValueError):
            for mapped in source.buffers or []:
                try:
                    mapped.close()
                except (OSError, ValueError, BufferError):
                    pass
            source.buffers = None
            cap.buffer = None

    def close(self) -> None:
        self.stop()
        if self._dev is not None:
            try:
                self._dev.close()
            except OSError:
                pass
        self._dev = self._cap = None

    def alive(self) -> bool:
        return os.path.exists(self.path)

    def fileno(self) -> int:
        return self._dev.fileno()


def _sysfs_serial(path: str) -> str:
    """A USB camera's serial number from sysfs (V4L2 itself does not report one), else ''."""
    name = os.path.basename(os.path.realpath(path))
    for f in glob.glob(f"/sys/class/video4linux/{name}/device/../serial"):
        try:
            with open(f, encoding="ascii", errors="replace") as fh:
                return fh.read().strip()
        except OSError:
            pass
    return ""


def open_capture(device: str, fmt: CaptureFormat):
    """The backend for ``device``: ``tcp://HOST:PORT`` (simulated camera) or a V4L2 device path."""
    if device.startswith("tcp://"):
        return SocketCapture(device, fmt)
    return V4L2Capture(device, fmt)
