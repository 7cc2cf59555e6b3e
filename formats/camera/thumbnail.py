"""A camera's live pictures: small JPEG thumbnails, a few a second, and their live message.

The live path (``<prefix>/clients/<id>/live/<stream>``, decimated, DROP) carries
no full-rate video: a camera client sends one frame of each frame stream as a
thumbnail in every ``1 / LIVE_FRAME_HZ`` slot of device time (the frames' ``t_ns``;
:data:`LIVE_FRAME_HZ` a second), no larger than
:data:`THUMB_SIZE`; every frame still goes whole to the run's files. The client
(acq_clients/publishing.py) makes them and the live views (acq_console/feed.py)
read them, both with this module.

- a JPEG frame that fits is sent as it is; a larger one is decoded at a reduced
  scale (JPEG's DCT scaling, :meth:`PIL.Image.Image.draft`), fitted and encoded
  again at :data:`THUMB_QUALITY`;
- a depth frame (16-bit PNG, millimetres) becomes 8-bit grey, 0 = nothing
  measured and 255 = :data:`DEPTH_FULL_MM` or further;
- an H.264 access unit does not decode on its own: H.264 streams have no live
  thumbnail.

The message is :data:`LIVE_HEAD` (``t_ns``, ``seq``, width, height, little
endian) followed by the JPEG's bytes.
"""

from __future__ import annotations

import io
import struct
from dataclasses import dataclass

import numpy as np

from acq_common.errors import FormatError

from .frames import JPEG_SOI, EncodedFrame

# 5 pictures a second show a hand's motion in a viewer at under 1 % of the live path's
# samples of a 30-client lab; 320 x 240 stays readable beside the taxel maps and keeps a
# thumbnail about 10-20 KB.
LIVE_FRAME_HZ = 5.0
THUMB_SIZE = (320, 240)
THUMB_QUALITY = 75
DEPTH_FULL_MM = 4000  # a depth thumbnail's white
LIVE_HEAD = struct.Struct("<qqHH")
THUMB_ENCODINGS = ("jpeg", "png")  # the frame encodings that decode on their own


@dataclass(frozen=True)
class Thumbnail:
    """One live picture of a frame stream: a JPEG of ``width`` x ``height`` pixels."""

    t_ns: int
    seq: int
    width: int
    height: int
    jpeg: bytes


LIVE_PERIOD_NS = round(1e9 / LIVE_FRAME_HZ)  # a live slot of device time: one thumbnail goes out per slot


def thumbnail(frame: EncodedFrame, size: tuple[int, int] = THUMB_SIZE) -> Thumbnail | None:
    """The frame as a live thumbnail, or None for a frame that does not decode on its own (H.264)."""
    if frame.encoding not in THUMB_ENCODINGS:
        return None
    from PIL import Image

    img: Image.Image
    try:
        img = Image.open(io.BytesIO(frame.data))
        if frame.encoding == "jpeg" and img.width <= size[0] and img.height <= size[1]:
            return Thumbnail(frame.t_ns, frame.seq, img.width, img.height, frame.data)
        if frame.encoding == "jpeg":
            img.draft("RGB", size)  # decode at the smallest DCT scale still at least ``size``
        img.load()
    except (OSError, ValueError, Image.DecompressionBombError) as exc:
        raise FormatError(f"{frame.stream} frame {frame.seq}: not a {frame.encoding} picture: {exc}") from exc
    if img.mode in ("I;16", "I;16L", "I;16B", "I"):
        depth = np.asarray(img, dtype=np.float32)
        img = Image.fromarray(np.clip(depth * (255.0 / DEPTH_FULL_MM), 0, 255).astype(np.uint8))
    elif img.mode not in ("RGB", "L"):
        img = img.convert("RGB")
    img.thumbnail(size, Image.Resampling.BILINEAR)
    out = io.BytesIO()
    img.save(out, format="JPEG", quality=THUMB_QUALITY)
    return Thumbnail(frame.t_ns, frame.seq, img.width, img.height, out.getvalue())


def pack_live(th: Thumbnail) -> bytes:
    """A thumbnail as its live message."""
    return LIVE_HEAD.pack(th.t_ns, th.seq, th.width, th.height) + th.jpeg


def unpack_live(payload: bytes) -> Thumbnail:
    """A live message back as its thumbnail; FormatError if it is not one."""
    if len(payload) <= LIVE_HEAD.size:
        raise FormatError(f"a live picture of {len(payload)} bytes: shorter than its head")
    t_ns, seq, w, h = LIVE_HEAD.unpack_from(payload)
    jpeg = bytes(payload[LIVE_HEAD.size:])
    if not jpeg.startswith(JPEG_SOI) or not w or not h:
        raise FormatError("a live picture that is not a JPEG")
    return Thumbnail(t_ns, seq, w, h, jpeg)
