"""H.264 encoding of a camera's frames for long runs (PyAV's libx264; extra ``video``).

One access unit per frame, in frame order: ``ultrafast`` with ``zerolatency`` (no
frame is held back, no B-frames), so each frame comes out as it goes in, and its
instant and sequence number stay its own. A key frame every ``gop`` frames carries
SPS/PPS (``repeat-headers``), as Foxglove's ``foxglove.CompressedVideo`` asks: a
player can start at any key frame. MJPEG frames are decoded by FFmpeg's own decoder
(no numpy picture in between), YUYV frames wrapped as they are.
"""

from __future__ import annotations

from fractions import Fraction

from acq_common.extras import import_extra

CRF = 23  # libx264's default quality
PRESET = "ultrafast"  # the least CPU: a client must keep up with its camera on a device computer


class H264Encoder:
    """Encode ``mjpeg`` or ``yuyv`` frames of ``width x height`` to H.264 (Annex B)."""

    def __init__(self, source: str, width: int, height: int, fps: float, *, gop: int) -> None:
        av = import_extra("av", "H.264 encoding of camera frames")
        self._av = av
        self.source = source
        self.width, self.height = width, height
        enc = av.CodecContext.create("libx264", "w")
        enc.width, enc.height, enc.pix_fmt = width, height, "yuv420p"
        enc.time_base = Fraction(1, 90_000)
        enc.framerate = Fraction(fps).limit_denominator(1000)
        enc.gop_size = int(gop)
        enc.options = {"preset": PRESET, "tune": "zerolatency", "crf": str(CRF), "bframes": "0",
                       "repeat-headers": "1", "forced-idr": "1", "keyint": str(int(gop)), "min-keyint": str(int(gop))}
        enc.open()
        self._enc = enc
        self._jpeg = av.CodecContext.create("mjpeg", "r") if source == "mjpeg" else None
        self._n = 0
        self._any_type = av.video.frame.PictureType.NONE
        self._intra = av.video.frame.PictureType.I

    def encode(self, data: bytes, *, key: bool = False) -> list[tuple[bytes, bool]]:
        """The access units (bytes, key frame) for one frame: one, with ``zerolatency``; ``key``
        makes it a key frame (a run's first), whatever the GOP says."""
        if self._jpeg is not None:
            pictures = self._jpeg.decode(self._av.Packet(data))
        else:
            import numpy as np

            raw = np.frombuffer(data, np.uint8, count=self.width * self.height * 2).reshape(self.height, self.width * 2)
            pictures = [self._av.VideoFrame.from_ndarray(raw, format="yuyv422")]
        out = []
        for pic in pictures:
            pic = pic.reformat(format="yuv420p")
            pic.pts = self._n
            # a decoded JPEG says "intra", which would make every frame a key frame: the GOP decides,
            # unless this one must be a key frame
            pic.pict_type = self._intra if key else self._any_type
            self._n += 1
            out += [(bytes(p), bool(p.is_keyframe)) for p in self._enc.encode(pic)]
        return out
