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
after it. A camera's sensor does not wait for the computer: a simulator held up
by a busy host still takes every frame that fell due meanwhile at its instant and
sends it as soon as it can, as a driver hands over its queued buffers. Only slots
more than ``CATCH_UP_S`` behind are skipped, and their sequence numbers with them
(dropped frames, as a camera whose queue overflowed drops them).

The local lab (replay/lab.py) runs it in a process of its own, as it does a serial
simulator. It needs no schedule anchor to agree with the other devices: like a real
camera it runs freely, and each frame shows the world at its true wall-clock instant,
which is the world time the other simulators' scenario sources map their samples to
(acq_synthetic.worlds.WorldClock). The lab gives it the scenario and seed of theirs
(``scene=``, ``seed=``), so the hand it draws is the hand the glove measures.

Given one stream of a recording as its source (``source=``:class:`replay.recorded_frames.RecordedFrames`,
``handle replay``), it serves the recorded frames instead, in the one format and size recorded
(``driver_config`` names them): each frame's recorded JPEG bytes (or a depth frame as Z16)
and sequence number, frame ``k`` taken at ``anchor + schedule(k)`` (the lab's common anchor,
a ``time.monotonic()`` value; nothing is sent before the anchor is set), so the recorded
spacing is kept. None is dropped: a frame due while the simulator is late is sent late,
stamped at its instant. A recording of several streams is served by one simulator each,
which one client opens together (:meth:`CameraSimulator.joint_config`).
"""

from __future__ import annotations

import io
import json
import logging
import socket
import threading
import time
from typing import Any

import numpy as np

from acq_common.errors import ReplayError, SimulateError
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
from replay.recorded_frames import RecordedFrames

log = logging.getLogger("handle.sim_camera")
DEFAULT_SIZE = (640, 480)
DEFAULT_FPS = 30.0
DEPTH_CODE_MM = 4000  # the depth view's timecode blocks: 0 and this many millimetres
JPEG_QUALITY = 80
CATCH_UP_S = 1.0  # how far behind its slots the simulator still sends every frame; beyond, it skips them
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
                 serial: str = IDENTITY["serial"], recorded: RecordedFrames | None = None) -> None:
        self.scene = scene
        self.recorded = recorded
        self.rate_hz = float(rate_hz) if recorded is None else recorded.fps  # (a replay's speed is its client's clock_scale)
        self.size = parse_size(size if recorded is None or recorded.size is None else recorded.size)
        self.drift = float(drift_ppm) * 1e-6
        self.identity = {**IDENTITY, "serial": serial}
        self.truth: list[tuple[int, int]] | None = [] if keep_truth else None
        self.sent_ns = None
        self.records_sent = 0
        self.skipped = 0
        self._seq = 0
        self._drop = 0
        self._damage = 0
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        self._conn: socket.socket | None = None
        self._anchor: float | None = None
        self._anchor_moved = threading.Event()
        self._next = 0  # the next recorded frame to replay
        try:
            self._sock = socket.create_server((host, int(port)))
        except OSError as exc:
            raise SimulateError(f"camera simulator: cannot listen on {host}:{port}: {exc.strerror}") from exc
        self.address = f"tcp://{host}:{self._sock.getsockname()[1]}"

    @classmethod
    def open(cls, *, rate_hz: float | None = None, source=None, url: str | None = None, drift_ppm: float = 0.0,
             keep_truth: bool = False, keep_send_times: bool = False, scene: str = "grasp", seed: int = 0,
             size: str = "640x480", serial: str = IDENTITY["serial"], schedule=None) -> CameraSimulator:
        """The simulators' common constructor (replay/simulators.py): ``url`` is the address to serve on;
        a recording as ``source`` is replayed (its own ``schedule``)."""
        host, port = parse_address(url) if url else ("127.0.0.1", 0)
        recorded = source if isinstance(source, RecordedFrames) else None
        world = CameraScene(scene, seed=int(seed), world=None if recorded else source)
        return cls(scene=world, rate_hz=rate_hz or DEFAULT_FPS, size=size, host=host, port=port,
                   drift_ppm=drift_ppm, keep_truth=keep_truth, serial=serial, recorded=recorded)

    @property
    def anchor(self) -> float | None:
        """The instant (``time.monotonic()``) a recording's schedule counts from."""
        return self._anchor

    @anchor.setter
    def anchor(self, value: float | None) -> None:
        self._anchor = value
        self._anchor_moved.set()

    @property
    def slots_done(self) -> int:
        """Frames of its recording (or slots of its live stream) behind it."""
        return self._next if self.recorded is not None else self.records_sent + self.skipped

    @property
    def driver_config(self) -> dict[str, Any]:
        served = {"format": self.recorded.format} if self.recorded is not None else {}
        return {"address": self.address, **served, "size": f"{self.size[0]}x{self.size[1]}", "fps": self.rate_hz}

    @staticmethod
    def joint_config(configs: list[dict[str, Any]]) -> dict[str, Any]:
        """The driver configuration of one client opening several simulated cameras as the nodes of
        one camera (a stereo pair, colour and depth): each node's address, format and size, in order
        and comma-separated; their one frame rate."""
        rates = {float(c["fps"]) for c in configs}
        if len(rates) != 1:
            raise SimulateError(f"cameras at {', '.join(map(str, sorted(rates)))} fps: one client's nodes share one rate")
        out: dict[str, Any] = {k: ",".join(str(c.get(k, "mjpeg")) for c in configs)
                               for k in ("address", "format", "size")}
        return {**out, "fps": rates.pop()}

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

    def warm_up(self) -> None:
        """Draw one picture now (the encoder's import, the world's current cycle), not when the first
        frame is due: paid inside the stream, it would make the first frames late. The scene takes
        world times (wall clock), so a picture drawn early shifts nothing."""
        if self.recorded is None:
            self._picture("mjpeg", self.size, time.time_ns(), 0)

    def drop_frames(self, n: int) -> None:
        """Drop the next ``n`` frames (their slots pass without a frame, their numbers skipped)."""
        self._drop += int(n)

    def damage_frames(self, n: int) -> None:
        """Send the next ``n`` frames cut to half their bytes (a buffer a camera filled only in part)."""
        self._damage += int(n)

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
            if self.recorded is not None and (fmt != self.recorded.format or size != self.size):
                raise ValueError(f"{fmt} {size[0]}x{size[1]}: the recording replayed holds "
                                 f"{self.size[0]}x{self.size[1]} frames served as {self.recorded.format}")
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
        if self.recorded is not None:
            return self._replay(conn, self.recorded)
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
            if now > due + CATCH_UP_S * 1e9:  # too far behind: the camera drops the frames of the slots passed
                late = (now - due) // period
                k += late
                self._seq += late
                self.skipped += late
                continue
            self._stop.wait(max(0.0, (due - time.monotonic_ns()) / 1e9))
            stamp = t0 + round((due - t0) * (1.0 + self.drift))
            if self.truth is not None:  # noted first: a reader may have the frame before sendall returns
                self.truth.append((seq, t_true))
            if self._damage:  # damaged on purpose (tests): the buffer's second half never filled
                self._damage -= 1
                data = data[: len(data) // 2]
            conn.sendall(pack_buffer(stamp, seq, data))
            self.records_sent += 1
            self._seq += 1
            k += 1

    def _replay(self, conn: socket.socket, recorded: RecordedFrames) -> None:
        """The recorded frames from the next one on, each at ``anchor + schedule(k)``; each is read
        (a depth frame decoded) before it is due, so its sending does not wait for that."""
        ready: tuple[int, int, bytes] | None = None  # (k, seq, bytes served)
        while not self._stop.is_set() and (at := recorded.schedule(self._next)) is not None:
            if ready is None or ready[0] != self._next:
                try:
                    ready = (self._next, *recorded.frame(self._next))
                except ReplayError as exc:  # damaged frame: missing in the replay, as its check reports
                    log.error("%s", exc)
                    self._next += 1
                    continue
            self._anchor_moved.clear()
            anchor = self._anchor
            left = (anchor + at - time.monotonic()) if anchor is not None else 0.2
            if anchor is None or left > 0:  # not due yet (or no anchor): wait, woken by a new anchor
                self._anchor_moved.wait(min(left, 0.2) if anchor is not None else 0.2)
                continue
            conn.sendall(pack_buffer(round((anchor + at) * 1e9), ready[1], ready[2]))
            self.records_sent += 1
            self._next += 1
        self._hold(conn)

    def _hold(self, conn: socket.socket) -> None:
        """Keep the link open and silent once the recording has been played (the camera is still
        there) until the client closes it or the simulator stops."""
        conn.settimeout(0.2)
        while not self._stop.is_set():
            try:
                if not conn.recv(4096):
                    return
            except TimeoutError:
                continue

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
