"""``foxglove_msgs/msg/CompressedImage`` and ``CompressedVideo`` as ROS 2 messages (ros2msg, CDR).

The well-known schemas Foxglove plays as ``foxglove.CompressedImage`` (JPEG, PNG) and
``foxglove.CompressedVideo`` (H.264 Annex B, one access unit per message), in the
encoding every other channel of the project's MCAP files uses. Both have the same
fields (timestamp, frame_id, data, format), so one codec serves both.
"""

from __future__ import annotations

import struct

from acq_common.errors import RecordError

SCHEMA_NAME = "foxglove_msgs/msg/CompressedImage"
SCHEMA_TEXT = """builtin_interfaces/Time timestamp
string frame_id
uint8[] data
string format
================================================================================
MSG: builtin_interfaces/Time
int32 sec
uint32 nanosec
"""
VIDEO_SCHEMA_NAME = "foxglove_msgs/msg/CompressedVideo"
VIDEO_SCHEMA_TEXT = SCHEMA_TEXT  # the same fields, in the same order
VIDEO_ENCODINGS = ("h264",)


def schema_of(encoding: str) -> tuple[str, str]:
    """(schema name, ros2msg text) of the messages that carry frames in ``encoding``."""
    return (VIDEO_SCHEMA_NAME, VIDEO_SCHEMA_TEXT) if encoding in VIDEO_ENCODINGS else (SCHEMA_NAME, SCHEMA_TEXT)


_CDR_LE = b"\x00\x01\x00\x00"
_TIME = struct.Struct("<iI")
_U32 = struct.Struct("<I")


def _pad(n: int) -> bytes:
    return b"\x00" * (-n % 4)


def _string(text: str, at: int) -> bytes:
    raw = text.encode() + b"\x00"
    return _pad(at) + _U32.pack(len(raw)) + raw


def encode(t_ns: int, frame_id: str, data: bytes, fmt: str) -> bytes:
    """The CDR message of one picture stamped ``t_ns``."""
    out = bytearray(_TIME.pack(*divmod(t_ns, 1_000_000_000)))
    out += _string(frame_id, len(out))
    out += _pad(len(out)) + _U32.pack(len(data))
    out += data
    out += _string(fmt, len(out))
    return _CDR_LE + bytes(out)


def decode(msg: bytes | memoryview) -> tuple[int, str, memoryview, str]:
    """(t_ns, frame_id, data, format) of a message written by :func:`encode`."""
    view = memoryview(msg)
    if bytes(view[:2]) != _CDR_LE[:2]:
        raise RecordError("CompressedImage: not little-endian CDR")
    body = view[4:]
    try:
        sec, nsec = _TIME.unpack_from(body, 0)
        pos = 8
        frame_id, pos = _read_string(body, pos)
        pos += -pos % 4
        (n,) = _U32.unpack_from(body, pos)
        pos += 4
        if pos + n > len(body):
            raise RecordError("CompressedImage: data runs past the message")
        data = body[pos : pos + n]
        fmt, _ = _read_string(body, pos + n)
    except struct.error as exc:
        raise RecordError(f"CompressedImage: message too short: {exc}") from exc
    return sec * 1_000_000_000 + nsec, frame_id, data, fmt


def _read_string(body: memoryview, pos: int) -> tuple[str, int]:
    pos += -pos % 4
    (n,) = _U32.unpack_from(body, pos)
    pos += 4
    if n == 0 or pos + n > len(body):
        raise RecordError("CompressedImage: bad string")
    return bytes(body[pos : pos + n - 1]).decode(), pos + n
