"""The simulated camera's capture link: V4L2's buffer queue over a TCP stream.

``handle simulate camera`` serves it; the camera driver reads it behind the same
capture interface as a ``/dev/videoN`` device (acq_clients/devices/camera.py).
The client opens ``tcp://HOST:PORT`` and sends one JSON line, the format it sets
(as VIDIOC_S_FMT/S_PARM do): ``{"format": "mjpeg", "width": 640, "height": 480,
"fps": 30, "stream": true}``. The camera answers one JSON line: what it is
(``driver``, ``card``, ``bus``, ``serial``, as VIDIOC_QUERYCAP says) and the format
it took, or ``{"error": ...}``. With ``"stream": false`` it then closes (the
client only asked what it is); else it sends one buffer per frame, as
VIDIOC_DQBUF gives it, until the client closes (STREAMOFF)::

    u64 timestamp_ns   the camera's clock (monotonic) at the frame's instant
    u64 sequence       frame counter; a skipped number is a dropped frame
    u32 flags          FLAG_TSTAMP_SOE: stamped at start of exposure (else end of readout)
    u32 bytesused      then that many bytes of picture (MJPEG, YUYV or Z16)

all little endian.
"""

from __future__ import annotations

import json
import struct

from acq_common.errors import ProtocolError

SCHEME = "tcp://"
FORMATS = ("mjpeg", "yuyv", "z16")
BUFFER_HEAD = struct.Struct("<QQII")
FLAG_TSTAMP_SOE = 0x1
MAX_LINE = 4096
MAX_FRAME = 64 << 20


def parse_address(address: str) -> tuple[str, int]:
    """``(host, port)`` of ``tcp://HOST:PORT``."""
    if not address.startswith(SCHEME):
        raise ProtocolError(f"camera address {address!r}: expected {SCHEME}HOST:PORT")
    host, sep, port = address[len(SCHEME) :].rpartition(":")
    if not sep or not port.isdigit():
        raise ProtocolError(f"camera address {address!r}: expected {SCHEME}HOST:PORT")
    return host.strip("[]"), int(port)


def json_line(obj: dict) -> bytes:
    return json.dumps(obj).encode() + b"\n"


def pack_buffer(timestamp_ns: int, sequence: int, data: bytes, flags: int = FLAG_TSTAMP_SOE) -> bytes:
    return BUFFER_HEAD.pack(timestamp_ns, sequence, flags, len(data)) + data


class BufferParser:
    """Incremental parser of the buffer stream: ``feed(bytes)`` -> whole buffers so far."""

    def __init__(self) -> None:
        self._buf = bytearray()

    def feed(self, data: bytes) -> list[tuple[int, int, int, bytes]]:
        """``(timestamp_ns, sequence, flags, data)`` of each buffer completed by ``data``."""
        self._buf += data
        out, pos = [], 0
        while len(self._buf) - pos >= BUFFER_HEAD.size:
            ts, seq, flags, n = BUFFER_HEAD.unpack_from(self._buf, pos)
            if n > MAX_FRAME:
                raise ProtocolError(f"camera buffer of {n} bytes: not a camera stream")
            end = pos + BUFFER_HEAD.size + n
            if end > len(self._buf):
                break
            out.append((ts, seq, flags, bytes(self._buf[pos + BUFFER_HEAD.size : end])))
            pos = end
        del self._buf[:pos]
        return out
