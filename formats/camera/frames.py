"""Encoded frames, their index, and the header and footer of a camera recording."""

from __future__ import annotations

import socket
import time
from dataclasses import asdict, dataclass, field
from typing import Any

import numpy as np

from acq_common.errors import UnknownStreamError
from formats.catalog import FRAME_DEVICES, encoded_stream
from formats.crc import crc32
from formats.meta import FORMAT_VERSION, Footer

# One row of the per-frame index: what ties a frame's instant to its bytes.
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


@dataclass
class FrameIndex:
    """The index rows of one stream (arrays of :data:`INDEX_DTYPE`)."""

    stream: str
    rows: np.ndarray

    def __len__(self) -> int:
        return len(self.rows)


@dataclass
class CameraHeader:
    """Who recorded what: the camera's identity, the driver configuration, the frame streams.

    ``sensors`` gives each stream's picture: ``{"camera/color": {"encoding": "jpeg",
    "width": 640, "height": 480, "pixel_format": "MJPG"}}``.
    """

    device: str
    streams: list[str]
    sensors: dict[str, dict[str, Any]] = field(default_factory=dict)
    client_id: str = "local"
    session_id: str = ""
    run_id: str = ""
    device_info: dict[str, str] = field(default_factory=dict)
    config: dict[str, Any] = field(default_factory=dict)
    host: str = field(default_factory=socket.gethostname)
    created_ns: int = field(default_factory=time.time_ns)
    format_version: str = FORMAT_VERSION

    def __post_init__(self) -> None:
        if self.device not in FRAME_DEVICES:
            raise UnknownStreamError(f"{self.device!r} records no frame streams; known: {', '.join(FRAME_DEVICES)}")
        for name in self.streams:
            spec = encoded_stream(name)
            enc = self.sensors.get(name, {}).get("encoding", spec.encodings[0])
            if enc not in spec.encodings:
                raise ValueError(f"{name}: encoding {enc!r} not one of {', '.join(spec.encodings)}")

    def encoding(self, name: str) -> str:
        return self.sensors.get(name, {}).get("encoding", encoded_stream(name).encodings[0])

    def to_dict(self) -> dict[str, Any]:
        return asdict(self)

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> "CameraHeader":
        return cls(**{k: d[k] for k in cls.__dataclass_fields__ if k in d})


CameraFooter = Footer  # counts, span, drops, how it closed: the same record as every recording's
