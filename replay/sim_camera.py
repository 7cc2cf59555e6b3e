"""A simulated camera: the shared simulated world, drawn, with a burned-in timecode.

``handle simulate camera`` renders the world the other simulators share
(acq_synthetic/camera_world.py: the hand's grasp, or the press on the softness pad)
at each frame's true instant and burns that instant and the frame number into
the picture (acq_synthetic/timecode.py). It serves the frames on the capture link
of acq_wire/camera_link.py, which the camera driver opens as
``--device tcp://HOST:PORT`` behind the same capture interface as a V4L2 device.

Like a camera's sensor, each frame is taken at its slot's instant (``period``
apart on the simulator's clock, which runs ``drift_ppm`` fast): the buffer's
timestamp is that instant on the camera's clock, whenever the frame is sent
after it. A slot the simulator could not make in time is skipped, and its
sequence number with it (a dropped frame, as a real camera drops one).
"""

from __future__ import annotations

import io
import json
import socket
import threading
import time
from typing import Any

import numpy as np

from acq_common.errors import SimulateError
from acq_common.transports import CAMERA
from acq_synthetic import timecode
from acq_synthetic.camera_world import CameraScene
from acq_wire.camera_link import (
    FORMATS,
    MAX_LINE,
    json_line,
    pack_buffer,
    parse_address,
)

DEFAULT_SIZE = (640, 480)
DEFAULT_FPS = 30.0
DEPTH_CODE_MM = 4000  # the depth view's timecode blocks: 0 and this many millimetres
JPEG_QUALITY = 80
IDENTITY = {"driver": "handle-sim", "card": "simulated camera", "serial": "SIMCAM-0001"}


def parse_size(size: str | tuple[int, int]) -> tuple[int, int]:
    """``(width, height)`` of ``"WxH"``."""
    if isinstance(size, (tuple, list)):
        return int(size[0]), int(size[1])
    w, sep, h = str(size).lower().partition("x")
    if not sep or not w.isdigit() or not h.isdigit() or int(w) <= 0 or int(h) <= 0:
        raise SimulateError(f"size {size!r}: expected WIDTHxHEIGHT, e.g. 640x480")
    return int(w), int(h)


def yuyv(rgb: np.ndarray) -> bytes:
    """An RGB picture as V4L2 YUYV (4:2:2, BT.601 limited range)."""
    f = rgb.astype(np.float32)
    y = 16 + 0.257 * f[..., 0] + 0.504 * f[..., 1] + 0.098 * f[..., 2]
    u = 128 - 0.148 * f[..., 0] - 0.291 * f[..., 1] + 0.439 * f[..., 2]
    v = 128 + 0.439 * f[..., 0] - 0.368 * f[..., 1] - 0.071 * f[..., 2]
    out = np.empty((rgb.shape[0], rgb.shape[1] * 2), np.uint8)
    out[:, 0::2] = np.clip(y, 0, 255)
    out[:, 1::4] = np.clip((u[:, 0::2] + u[:, 1::2]) / 2, 0, 255)
    out[:, 3::4] = np.clip((v[:, 0::2] + v[:, 1::2]) / 2, 0, 255)
    return out.tobytes()


class CameraSimulator:
    """Serve rendered, timecoded frames on ``tcp://host:port`` (one client at a time)."""

    transport = CAMERA
    has_serial_number = True  # open(serial=...) names the simulated camera

    def __init__(self, *, scene: CameraScene, rate_hz: float = DEFAULT_FPS, size=DEFAULT_SIZE,
                 host: str = "127.0.0.1", port: int = 0, drift_ppm: float = 0.0, keep_truth: bool = False,
                 serial: str = IDENTITY["serial"]) -> None:
        self.scene = scene
        self.rate_hz = float(rate_hz)
        self.size = parse_size(size)
        self.drift = float(drift_ppm) * 1e-6
        self.identity = {**IDENTITY, "serial": serial}
        self.truth: list[tuple[int, int]] | None = [] if keep_truth else None
        self.sent_ns = None
        self.records_sent = 0
        self.skipped = 0
        self._seq = 0
        self._drop = 0
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        self._conn: socket.socket | None = None
        try:
            self._sock = socket.create_server((host, int(port)))
        except OSError as exc:
            raise SimulateError(f"camera simulator: cannot listen on {host}:{port}: {exc.strerror}") from exc
        self.address = f"tcp://{host}:{self._sock.getsockname()[1]}"

    @classmethod
    def open(cls, *, rate_hz: float | None = None, source=None, url: str | None = None, drift_ppm: float = 0.0,
             keep_truth: bool = False, keep_send_times: bool = False, scene: str = "grasp", seed: int = 0,
             size: str = "640x480", serial: str = IDENTITY["serial"]) -> CameraSimulator:
        """The simulators' common constructor (replay/simulators.py): ``url`` is the address to serve on."""
        host, port = parse_address(url) if url else ("127.0.0.1", 0)
        world = CameraScene(scene, seed=int(seed), world=source)
        return cls(scene=world, rate_hz=rate_hz or DEFAULT_FPS, size=size, host=host, port=port,
                   drift_ppm=drift_ppm, keep_truth=keep_truth, serial=serial)

    @property
    def driver_config(self) -> dict[str, Any]:
        return {"address": self.address, "size": f"{self.size[0]}x{self.size[1]}", "fps": self.rate_hz}

    def start(self) -> CameraSimulator:
        self._thread = threading.Thread(target=self._serve, name="sim-camera", daemon=True)
        self._thread.start()
        return self

    def stop(self) -> None:
        self._stop.set()
        self.drop_client()
        try:
            self._sock.close()
        except OSError:
            pass
        if self._thread is not None:
            self._thread.join(timeout=5)

    def drop_frames(self, n: int) -> None:
        """Drop the next ``n`` frames (their slots pass without a frame, their numbers skipped)."""
        self._drop += int(n)

    def drop_client(self) -> None:
        """Cut the connected client off (the camera unplugged); the next one may connect."""
        conn = self._conn
        if conn is not None:
            try:
                conn.shutdown(socket.SHUT_RDWR)
            except OSError:
                pass

    def __enter__(self) -> CameraSimulator:
        return self.start()

    def __exit__(self, *exc) -> None:
        self.stop()

    # -- serving ----------------------------------------------------------------
    def _serve(self) -> None:
        self._sock.settimeout(0.2)
        while not self._stop.is_set():
            try:
                conn, _ = self._sock.accept()
            except TimeoutError:
                continue
            except OSError:
                return
            self._conn = conn
            try:
                with conn:
                    conn.settimeout(None)
                    fmt, size, fps = self._negotiate(conn)
                    if fmt:
                        self._stream(conn, fmt, size, fps)
            except OSError:
                pass  # the client went away: wait for the next one
            finally:
                self._conn = None

    def _negotiate(self, conn: socket.socket) -> tuple[str, tuple[int, int], float]:
        line = conn.makefile("rb").readline(MAX_LINE)
        try:
            req = json.loads(line)
            fmt = str(req.get("format", "mjpeg")).lower()
            size = parse_size((req.get("width", self.size[0]), req.get("height", self.size[1])))
            fps = float(req.get("fps", self.rate_hz))
            if fmt not in FORMATS or not fps > 0:
                raise ValueError(f"format {fmt!r} (known: {', '.join(FORMATS)}) at {fps} fps")
            if size[0] < timecode.MIN_WIDTH:
                raise ValueError(f"width {size[0]} below {timecode.MIN_WIDTH}")
        except (ValueError, TypeError, AttributeError, SimulateError) as exc:
            conn.sendall(json_line({"error": f"format refused: {exc}"}))
            return "", (0, 0), 0.0
        bus = f"tcp:{self.address[len('tcp://'):]}"
        conn.sendall(json_line({**self.identity, "bus": bus, "format": fmt, "width": size[0],
                                "height": size[1], "fps": fps}))
        if not req.get("stream", True):  # a query of what the camera is (an open without STREAMON)
            return "", (0, 0), 0.0
        return fmt, size, fps

    def _stream(self, conn: socket.socket, fmt: str, size: tuple[int, int], fps: float) -> None:
        period = round(1e9 / fps)
        wall_minus_mono = time.time_ns() - time.monotonic_ns()
        t0 = time.monotonic_ns() + period
        k = 0
        while not self._stop.is_set():
            if self._drop:  # frames dropped on purpose (tests): their slots and numbers skipped
                n, self._drop = self._drop, 0
                k, self._seq, self.skipped = k + n, self._seq + n, self.skipped + n
            due = t0 + k * period
            seq, t_true = self._seq, due + wall_minus_mono
            data = self._picture(fmt, size, t_true, seq)
            now = time.monotonic_ns()
            if now > due + period:  # could not make this slot in time: the camera drops it
                late = (now - due) // period
                k += late
                self._seq += late
                self.skipped += late
                continue
            self._stop.wait(max(0.0, (due - time.monotonic_ns()) / 1e9))
            stamp = t0 + round((due - t0) * (1.0 + self.drift))
            if self.truth is not None:  # noted first: a reader may have the frame before sendall returns
                self.truth.append((seq, t_true))
            conn.sendall(pack_buffer(stamp, seq, data))
            self.records_sent += 1
            self._seq += 1
            k += 1

    def _picture(self, fmt: str, size: tuple[int, int], t_ns: int, seq: int) -> bytes:
        w, h = size
        if fmt == "z16":
            depth = self.scene.depth(t_ns / 1e9, w, h)
            return timecode.burn(depth, t_ns, seq, high=DEPTH_CODE_MM).astype("<u2").tobytes()
        rgb = timecode.burn(self.scene.colour(t_ns / 1e9, w, h), t_ns, seq)
        if fmt == "yuyv":
            return yuyv(rgb)
        from PIL import Image

        buf = io.BytesIO()
        Image.fromarray(rgb).save(buf, format="JPEG", quality=JPEG_QUALITY)
        return buf.getvalue()
