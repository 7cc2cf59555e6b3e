"""Camera driver: V4L2 (UVC webcams, RealSense, Kinect via gspca_kinect) or the simulated camera.

``--device /dev/videoN`` (option ``address``) captures through linuxpy (memory-mapped buffers);
``--device tcp://HOST:PORT`` reads ``handle simulate camera`` through the same
capture interface (capture.py). Pixel formats: ``mjpeg`` (frames passed through
as JPEG, never decoded), ``yuyv`` (encoded to JPEG here), ``z16`` (depth, encoded
to 16-bit PNG, stream ``camera/depth``). Option ``encode=h264`` (``--option encode=h264``,
``gop`` frames between key frames, default a second's) encodes colour frames to H.264
for long runs (h264.py; extra ``video``), stored as ``foxglove.CompressedVideo``.

Time: each V4L2 buffer carries the kernel's timestamp of the frame (its
CLOCK_MONOTONIC; start of exposure when the driver flags V4L2_BUF_FLAG_TSTAMP_SRC_SOE,
else end of readout, as UVC reports: ``timestamp_source`` in the header says which)
and a sequence number. The timestamp is the device time of the device clock
(devclock.py), mapped to the client clock by its envelope fit; a skipped sequence
number is a dropped frame; the read time is kept beside (docs/time.md, "Cameras").
Identity: driver, card, bus and serial (sysfs, where the camera has one); after a
reconnect another camera is refused, as for every device.
"""

from __future__ import annotations

import io
import select
from dataclasses import dataclass, field
from typing import Any, ClassVar

import numpy as np

from acq_common.errors import DeviceOptionError
from acq_common.transports import CAMERA
from formats.camera.frames import JPEG_EOI, JPEG_SOI, EncodedFrame

from .base import WARMUP_NS, Device
from .capture import FOURCC, CaptureFormat, open_capture
from .devclock import DeviceClock
from .h264 import H264Encoder

ENCODINGS = ("copy", "h264")  # option encode: frames as the format gives them, or H.264 (long runs)
JPEG_QUALITY = 90  # of the JPEG a YUYV frame is encoded to
PNG_LEVEL = 1  # zlib level of depth PNGs: fast; depth compresses well even so


def parse_size(size: str) -> tuple[int, int]:
    w, sep, h = str(size).lower().partition("x")
    if not sep or not w.isdigit() or not h.isdigit() or int(w) <= 0 or int(h) <= 0:
        raise DeviceOptionError(f"camera: size {size!r}: expected WIDTHxHEIGHT, e.g. 640x480")
    return int(w), int(h)


@dataclass
class _Node:
    """One capture node of the camera, its stream and how its frames are encoded."""

    address: str
    fmt: CaptureFormat
    stream: str
    encoding: str
    cap: Any = None
    h264: H264Encoder | None = None
    key_at: int | None = None  # its next frame from this instant on is a key frame (a run starts)
    clock: DeviceClock = field(default_factory=DeviceClock)  # its own fit: nodes deliver out of each other's order


def _split(value: Any, n: int, what: str) -> list[str]:
    """A comma-separated option, one value per node (one value: the same for all)."""
    parts = [p.strip() for p in str(value).split(",") if p.strip()]
    if len(parts) == 1:
        return parts * n
    if len(parts) != n:
        raise DeviceOptionError(f"camera: {len(parts)} values of {what} for {n} devices")
    return parts


def stream_names(formats: list[str]) -> list[str]:
    """Streams of the nodes: one colour node records camera/color, two a stereo pair
    camera/left and camera/right; a depth node records camera/depth."""
    colour = [i for i, f in enumerate(formats) if f != "z16"]
    depth = [i for i, f in enumerate(formats) if f == "z16"]
    if len(colour) > 2 or len(depth) > 1:
        raise DeviceOptionError(f"camera: at most two colour devices (a stereo pair) and one depth device, "
                                f"not {', '.join(formats)}")
    names = [""] * len(formats)
    for k, i in enumerate(colour):
        names[i] = "camera/color" if len(colour) == 1 else ("camera/left", "camera/right")[k]
    for i in depth:
        names[i] = "camera/depth"
    return names


class Camera(Device[EncodedFrame]):
    """V4L2 capture nodes (or simulated cameras) as streams of encoded frames.

    ``address`` names one node, or several separated by commas that record together as
    the streams of one recording: a stereo pair's two cameras (``camera/left``,
    ``camera/right``) or a depth camera's colour and depth nodes (``camera/color``,
    ``camera/depth``); ``format`` and ``size`` then take one value, or one per node.
    Each node's frames are stamped by a device-clock fit of their own (the nodes deliver
    out of each other's order, and each has its own delay) and paired by time afterwards
    (formats/camera/pairing.py, ``handle inspect``).
    """

    transport = CAMERA

    device: ClassVar[str] = "camera"
    seq_source = "device"
    identity_keys: ClassVar[tuple[str, ...]] = ("driver", "card", "bus", "serial")

    def __init__(self, *, address: str = "", format: str = "mjpeg", size: str = "640x480", fps: float = 30.0,
                 encode: str = "copy", gop: int | None = None, **kw: Any) -> None:
        addresses = [a.strip() for a in str(address).split(",") if a.strip()]
        if not addresses:
            raise DeviceOptionError("camera: give --device /dev/videoN or the tcp:// address of a simulated camera")
        formats = [f.lower() for f in _split(format, len(addresses), "format")]
        for f in formats:
            if f not in FOURCC:
                raise DeviceOptionError(f"camera: format {f!r}: use one of {', '.join(FOURCC)}")
        if not float(fps) > 0:
            raise DeviceOptionError(f"camera: fps must be positive, not {fps}")
        sizes = [parse_size(z) for z in _split(size, len(addresses), "size")]
        if encode not in ENCODINGS or (encode == "h264" and all(f == "z16" for f in formats)):
            raise DeviceOptionError(f"camera: encode {encode!r}: use copy, or h264 for mjpeg/yuyv colour frames")
        gop = int(gop or round(float(fps)))  # a key frame a second: where a player can start
        kw.pop("rate_hz", None)
        h264: dict[str, Any] = {"gop": gop} if encode == "h264" else {}
        super().__init__(rate_hz=float(fps), address=address, format=",".join(formats),
                         size=",".join(f"{w}x{h}" for w, h in sizes), fps=float(fps), encode=encode, **h264, **kw)
        self._gop = gop
        self.nodes = [
            _Node(a, CaptureFormat(f, w, h, float(fps)), name,
                  "png" if f == "z16" else "h264" if encode == "h264" else "jpeg")
            for a, f, (w, h), name in zip(addresses, formats, sizes, stream_names(formats))]
        self.nodes[0].clock = self.devclock  # the first node's fit is the device's (its clock records)
        self._node_of = {n.stream: n for n in self.nodes}
        self.streams = [n.stream for n in self.nodes]
        self.encoding = self.nodes[0].encoding
        self.fmt = self.nodes[0].fmt
        if encode == "h264":
            H264Encoder(formats[0], *sizes[0], float(fps), gop=gop)  # a missing extra fails the open, not the run
        self.sensors = {n.stream: {"encoding": n.encoding, "width": n.fmt.width, "height": n.fmt.height,
                                   "pixel_format": FOURCC[n.fmt.format].strip(), "fps": float(fps),
                                   "device": n.address} for n in self.nodes}
        self._soe: bool | None = None
        # Device times of the frames held for the warm-up by (stream, provisional t_ns): the nodes'
        # first frames, read together, have one provisional stamp each (the read's time)
        self._held_of: dict[tuple[str, int], int] = {}

    def _restart_clock(self, reason: str) -> None:
        super()._restart_clock(reason)
        self._held_of.clear()
        for node in self.nodes[1:]:
            node.clock.restart(reason)

    def release_held(self) -> list[EncodedFrame]:
        """The base's warm-up release, each frame re-stamped by its own node's fit."""
        out, self._held = self._held, []
        for f in out:
            d = self._held_of.get((f.stream, f.t_ns + self.latency_ns))
            if d is not None:
                f.t_ns = int(self._node_of[f.stream].clock.remap(np.array([d], np.int64))[0]) - self.latency_ns
        self._held_d.clear()
        self._held_of.clear()
        self._held_since = None if self.devclock.span_ns >= WARMUP_NS else -1  # -1: timed out, hold no more
        return out

    def run_starts(self, t_ns: int) -> None:
        for node in self.nodes:
            node.key_at = int(t_ns)

    def device_rates(self) -> dict[str, float]:
        rate = self.rate_hz
        assert rate is not None, "a camera's rate is its fps"
        return {s: float(rate) for s in self.streams}

    def describe(self) -> dict[str, Any]:
        src = {None: "unknown", True: "start of exposure", False: "end of readout"}[self._soe]
        return {**super().describe(), "sensors": self.sensors, "timestamp_source": src}

    # -- the Device interface ------------------------------------------------
    def _open(self) -> None:
        infos = []
        try:
            for node in self.nodes:
                node.cap = open_capture(node.address, node.fmt)
                node.cap.open()
                infos.append(node.cap.info)
        except BaseException:
            self._close()
            raise
        # several nodes: each identity field names every node's, in order
        keys = dict.fromkeys(k for i in infos for k in i)
        self.info = {k: " + ".join(i.get(k, "") for i in infos) for k in keys}

    def _start(self) -> None:
        for node in self.nodes:
            if node.encoding == "h264":  # a new stream begins with a key frame
                node.h264 = H264Encoder(node.fmt.format, node.fmt.width, node.fmt.height, node.fmt.fps, gop=self._gop)
            node.cap.start()

    def _stop(self) -> None:
        for node in self.nodes:
            node.cap.stop()

    def _close(self) -> None:
        for node in self.nodes:
            if node.cap is not None:
                try:
                    node.cap.close()
                finally:
                    node.cap = None

    def _link_alive(self) -> bool:
        return all(n.cap is not None and n.cap.alive() for n in self.nodes)

    def _read_internal(self, timeout: float) -> list[EncodedFrame]:
        if len(self.nodes) == 1:
            got = [(self.nodes[0], self.nodes[0].cap.read(timeout))]
        else:
            got = [(n, n.cap.read(0)) for n in self.nodes]
            if not any(b for _, b in got):
                select.select([n.cap.fileno() for n in self.nodes], [], [], timeout)
                got = [(n, n.cap.read(0)) for n in self.nodes]
        if not any(b for _, b in got):
            return []
        read_ns = self.clock()
        out = []
        for node, bufs in got:
            for b in bufs:
                out += self._frames(node, b, read_ns)
        return out

    def _frames(self, node: _Node, b, read_ns: int) -> list[EncodedFrame]:
        self._soe = b.soe
        warming = self._warming()
        t = node.clock.map_one(b.timestamp_ns, read_ns)
        self._stamped(warming, read_ns, ((t, b.timestamp_ns),))
        if warming:
            self._held_of[(node.stream, t)] = b.timestamp_ns
        self.count_seq(node.stream, b.sequence)
        damage = damaged(node.fmt, b.data)
        if damage:
            self.reject(damage[0], detail=f"{node.stream} frame {b.sequence}: {damage[1]}")
            return []
        t -= self.latency_ns
        if node.h264 is None:
            return [EncodedFrame(node.stream, t, b.sequence, self._encode(node.fmt, b.data), node.encoding, read_ns)]
        force = node.key_at is not None and t >= node.key_at
        if force:
            node.key_at = None
        return [EncodedFrame(node.stream, t, b.sequence, unit, "h264", read_ns, key)
                for unit, key in node.h264.encode(b.data, key=force)]

    @staticmethod
    def _encode(cf: CaptureFormat, data: bytes) -> bytes:
        fmt = cf.format
        if fmt == "mjpeg":
            return data
        from PIL import Image

        buf = io.BytesIO()
        if fmt == "z16":
            depth = np.frombuffer(data, "<u2", count=cf.width * cf.height)
            Image.fromarray(depth.reshape(cf.height, cf.width)).save(buf, format="PNG",
                                                                                  compress_level=PNG_LEVEL)
        else:
            Image.fromarray(yuyv_to_rgb(data, cf.width, cf.height)).save(buf, format="JPEG",
                                                                                     quality=JPEG_QUALITY)
        return buf.getvalue()


JPEG_TAIL = 4096


def damaged(cf: CaptureFormat, data: bytes) -> tuple[str, str] | None:
    """``(reason, detail)`` for a buffer its format cannot be (None: whole).

    An MJPEG buffer is one JPEG: its start marker, and its end marker in the last
    ``JPEG_TAIL`` bytes (some cameras pad a buffer after it; coded data never holds the marker,
    its 0xFF bytes are stuffed); a YUYV or Z16 buffer holds two bytes per pixel. A camera hands
    over a buffer it filled only in part (a USB transfer lost) as it does a whole one: stored, it
    would claim a picture it does not hold."""
    if cf.format == "mjpeg":
        if not data.startswith(JPEG_SOI) or data.rfind(JPEG_EOI, max(2, len(data) - JPEG_TAIL)) < 0:
            return "jpeg", f"{len(data)} bytes without a JPEG's start and end markers (a buffer filled in part)"
        return None
    want = cf.width * cf.height * 2
    if len(data) < want:
        return "length", f"{len(data)} bytes where {cf.width}x{cf.height} {cf.format} takes {want}"
    return None


def yuyv_to_rgb(data: bytes, width: int, height: int) -> np.ndarray:
    """A YUYV (4:2:2, BT.601 limited range) picture as ``height x width x 3`` RGB."""
    p = np.frombuffer(data, np.uint8, count=width * height * 2).reshape(height, width // 2, 4).astype(np.float32)
    y = np.empty((height, width), np.float32)
    y[:, 0::2], y[:, 1::2] = p[..., 0], p[..., 2]
    u = np.repeat(p[..., 1], 2, axis=1) - 128
    v = np.repeat(p[..., 3], 2, axis=1) - 128
    c = 1.164 * (y - 16)
    rgb = np.stack([c + 1.596 * v, c - 0.392 * u - 0.813 * v, c + 2.017 * u], axis=-1)
    return np.clip(rgb, 0, 255).astype(np.uint8)
