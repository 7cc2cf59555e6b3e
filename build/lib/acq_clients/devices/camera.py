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
from typing import Any, ClassVar

import numpy as np

from acq_common.errors import DeviceOptionError
from formats.camera.frames import EncodedFrame

from .base import Device
from .capture import FOURCC, CaptureFormat, open_capture
from .h264 import H264Encoder

ENCODINGS = ("copy", "h264")  # option encode: frames as the format gives them, or H.264 (long runs)
JPEG_QUALITY = 90  # of the JPEG a YUYV frame is encoded to
PNG_LEVEL = 1  # zlib level of depth PNGs: fast; depth compresses well even so


def parse_size(size: str) -> tuple[int, int]:
    w, sep, h = str(size).lower().partition("x")
    if not sep or not w.isdigit() or not h.isdigit() or int(w) <= 0 or int(h) <= 0:
        raise DeviceOptionError(f"camera: size {size!r}: expected WIDTHxHEIGHT, e.g. 640x480")
    return int(w), int(h)


class Camera(Device):
    """One V4L2 capture node (or the simulated camera) as a stream of encoded frames."""

    device: ClassVar[str] = "camera"
    seq_source: ClassVar[str] = "device"
    identity_keys: ClassVar[tuple[str, ...]] = ("driver", "card", "bus", "serial")

    def __init__(self, *, address: str = "", format: str = "mjpeg", size: str = "640x480", fps: float = 30.0,
                 encode: str = "copy", gop: int | None = None, **kw: Any) -> None:
        fmt = str(format).lower()
        if fmt not in FOURCC:
            raise DeviceOptionError(f"camera: format {format!r}: use one of {', '.join(FOURCC)}")
        if not address:
            raise DeviceOptionError("camera: give --device /dev/videoN or the tcp:// address of a simulated camera")
        if not float(fps) > 0:
            raise DeviceOptionError(f"camera: fps must be positive, not {fps}")
        w, h = parse_size(size)
        if encode not in ENCODINGS or (encode == "h264" and fmt == "z16"):
            raise DeviceOptionError(f"camera: encode {encode!r}: use copy, or h264 for mjpeg/yuyv colour frames")
        gop = int(gop or round(float(fps)))  # a key frame a second: where a player can start
        kw.pop("rate_hz", None)
        super().__init__(rate_hz=float(fps), address=address, format=fmt, size=f"{w}x{h}", fps=float(fps),
                         encode=encode, **({"gop": gop} if encode == "h264" else {}), **kw)
        self.fmt = CaptureFormat(fmt, w, h, float(fps))
        self.streams = ["camera/depth" if fmt == "z16" else "camera/color"]
        self.encoding = "h264" if encode == "h264" else "png" if fmt == "z16" else "jpeg"
        self._gop = gop
        self._key_at: int | None = None  # the next frame from this instant on is a key frame (a run starts)
        self._h264: H264Encoder | None = None
        if encode == "h264":
            H264Encoder(fmt, w, h, float(fps), gop=gop)  # a missing extra or codec fails the open, not the run
        self.sensors = {self.streams[0]: {"encoding": self.encoding, "width": w, "height": h,
                                          "pixel_format": FOURCC[fmt].strip(), "fps": float(fps)}}
        self._cap = None
        self._soe: bool | None = None

    def run_starts(self, t_ns: int) -> None:
        self._key_at = int(t_ns)

    def device_rates(self) -> dict[str, float]:
        return {s: float(self.rate_hz) for s in self.streams}

    def describe(self) -> dict[str, Any]:
        src = {None: "unknown", True: "start of exposure", False: "end of readout"}[self._soe]
        return {**super().describe(), "sensors": self.sensors, "timestamp_source": src}

    # -- the Device interface ------------------------------------------------
    def _open(self) -> None:
        cap = open_capture(self.options["address"], self.fmt)
        cap.open()
        self._cap = cap
        self.info = dict(cap.info)

    def _start(self) -> None:
        if self.encoding == "h264":  # a new stream begins with a key frame
            self._h264 = H264Encoder(self.fmt.format, self.fmt.width, self.fmt.height, self.fmt.fps, gop=self._gop)
        self._cap.start()

    def _stop(self) -> None:
        self._cap.stop()

    def _close(self) -> None:
        if self._cap is not None:
            self._cap.close()
            self._cap = None

    def _link_alive(self) -> bool:
        return self._cap is not None and self._cap.alive()

    def _read_internal(self, timeout: float) -> list[EncodedFrame]:
        bufs = self._cap.read(timeout)
        if not bufs:
            return []
        read_ns = self.clock()
        name = self.streams[0]
        out = []
        for b in bufs:
            self._soe = b.soe
            warming = self._warming()
            t = self.devclock.map_one(b.timestamp_ns, read_ns)
            self._stamped(warming, read_ns, ((t, b.timestamp_ns),))
            self.count_seq(name, b.sequence)
            if self._h264 is not None:
                key_at = self._key_at
                force = key_at is not None and t - self.latency_ns >= key_at
                if force:
                    self._key_at = None
                out += [EncodedFrame(name, t - self.latency_ns, b.sequence, unit, "h264", read_ns, key)
                        for unit, key in self._h264.encode(b.data, key=force)]
            else:
                out.append(EncodedFrame(name, t - self.latency_ns, b.sequence, self._encode(b.data), self.encoding,
                                        read_ns))
        return out

    def _encode(self, data: bytes) -> bytes:
        fmt = self.fmt.format
        if fmt == "mjpeg":
            return data
        from PIL import Image

        buf = io.BytesIO()
        if fmt == "z16":
            depth = np.frombuffer(data, "<u2", count=self.fmt.width * self.fmt.height)
            Image.fromarray(depth.reshape(self.fmt.height, self.fmt.width)).save(buf, format="PNG",
                                                                                  compress_level=PNG_LEVEL)
        else:
            Image.fromarray(yuyv_to_rgb(data, self.fmt.width, self.fmt.height)).save(buf, format="JPEG",
                                                                                     quality=JPEG_QUALITY)
        return buf.getvalue()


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
