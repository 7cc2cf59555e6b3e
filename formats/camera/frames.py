"""Encoded frames, their index, and the header and footer of a camera recording."""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any, ClassVar

import numpy as np

from acq_common.errors import FormatError, UnknownStreamError
from formats.catalog import ENCODED_STREAMS, FRAME_DEVICES, encoded_stream
from formats.crc import crc32
from formats.meta import Footer, Header

# One row of the per-frame index: what ties a frame's instant to its bytes.
JPEG_SOI, JPEG_EOI = b"\xff\xd8", b"\xff\xd9"  # a JPEG's start and end markers
INDEX_DTYPE = np.dtype([("t_ns", "<i8"), ("t_read_ns", "<i8"), ("seq", "<i8"), ("size", "<u4"),
                        ("key", "u1"), ("crc", "<u4")])


def frame_crc(data: bytes) -> int:
    """CRC-32 (zlib's polynomial) of a frame's encoded bytes, as the index keeps it."""
    return crc32(data) & 0xFFFFFFFF


@dataclass(slots=True)
class EncodedFrame:
    """One encoded picture of one frame stream.

    ``t_ns`` is the instant the picture shows, on the client's clock (the
    device's capture time mapped by the device clock, docs/time.md); ``t_read_ns``
    the client's clock when the driver took it; ``seq`` the device's frame
    counter; ``data`` the encoded bytes in ``encoding`` (``jpeg``/``png``);
    ``key`` whether it decodes on its own (every JPEG and PNG frame does).
    """

    stream: str
    t_ns: int
    seq: int
    data: bytes
    encoding: str
    t_read_ns: int | None = None
    key: bool = True

    @property
    def read_ns(self) -> int:
        return self.t_ns if self.t_read_ns is None else self.t_read_ns

    @property
    def values(self) -> np.ndarray:
        """What a consumer of samples sees of a frame (the live view): its size in bytes."""
        return np.array([len(self.data)], dtype=np.int64)


@dataclass
class EncodedBlock:
    """Frames of one stream as a block: the arrays a recorder cuts and counts by, and the frames
    (``None`` in a block read from an index, which has no bytes)."""

    stream: str
    t_ns: np.ndarray
    seq: np.ndarray
    t_read_ns: np.ndarray
    frames: list[EncodedFrame] | None = None

    def __len__(self) -> int:
        return len(self.t_ns)

    @classmethod
    def from_frames(cls, stream: str, frames: list[EncodedFrame]) -> EncodedBlock:
        return cls(stream, np.array([f.t_ns for f in frames], np.int64), np.array([f.seq for f in frames], np.int64),
                   np.array([f.read_ns for f in frames], np.int64), list(frames))

    def take(self, idx: np.ndarray) -> EncodedBlock:
        """The frames at positions ``idx``."""
        frames = None if self.frames is None else [self.frames[i] for i in np.asarray(idx).tolist()]
        return EncodedBlock(self.stream, self.t_ns[idx], self.seq[idx], self.t_read_ns[idx], frames)


def h264_key(data: bytes) -> bool:
    """Whether an H.264 access unit (Annex B) holds an IDR picture: a key frame a decoder can start at."""
    view = memoryview(data)
    at = data.find(b"\x00\x00\x01")
    while at >= 0 and at + 3 < len(data):
        if view[at + 3] & 0x1F == 5:
            return True
        at = data.find(b"\x00\x00\x01", at + 3)
    return False


def not_samples(path: str, what: str) -> FormatError:
    """The error for a tool of sample recordings given a camera recording."""
    return FormatError(f"{path}: a camera recording (encoded frames): {what} does not take frames yet; "
                       "read them with formats.camera.mcap_read.FramesMcapReader, check them with handle inspect")


def block_of(stream: str, frames: list) -> Any:
    """Frames of one stream as the block its kind has: a FrameBlock, or an EncodedBlock."""
    if stream in ENCODED_STREAMS:
        return EncodedBlock.from_frames(stream, frames)
    from formats.frames import FrameBlock

    return FrameBlock.from_frames(stream, frames)


def header_for(device: str, **fields: Any):
    """The recording header of ``device``: a CameraHeader for a device of frames, else a Header
    (the camera's picture formats come from ``config["sensors"]``, as its driver describes them)."""
    if device in FRAME_DEVICES:
        return CameraHeader(device=device, sensors=dict(fields.get("config", {}).get("sensors", {})), **fields)
    from formats.meta import Header

    return Header(device=device, **fields)


@dataclass
class FrameIndex:
    """The index rows of one stream (arrays of :data:`INDEX_DTYPE`)."""

    stream: str
    rows: np.ndarray

    def __len__(self) -> int:
        return len(self.rows)


@dataclass
class CameraHeader(Header):
    """A recording's header (:class:`formats.meta.Header`) for frame streams, and each one's picture.

    ``sensors`` gives each stream's picture: ``{"camera/color": {"encoding": "jpeg",
    "width": 640, "height": 480, "pixel_format": "MJPG"}}``.
    """

    sensors: dict[str, dict[str, Any]] = field(default_factory=dict)
    kind: ClassVar[str] = "frames"  # formats.open_writer opens the camera writers for it

    def __post_init__(self) -> None:  # frame streams: the encoded catalog, not the sample one
        if self.device not in FRAME_DEVICES:
            raise UnknownStreamError(f"{self.device!r} records no frame streams; known: {', '.join(FRAME_DEVICES)}")
        for name in self.streams:
            spec = encoded_stream(name)
            enc = self.sensors.get(name, {}).get("encoding", spec.encodings[0])
            if enc not in spec.encodings:
                raise ValueError(f"{name}: encoding {enc!r} not one of {', '.join(spec.encodings)}")

    def encoding(self, name: str) -> str:
        return self.sensors.get(name, {}).get("encoding", encoded_stream(name).encodings[0])


CameraFooter = Footer  # counts, span, drops, how it closed: the same record as every recording's
