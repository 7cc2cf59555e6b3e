"""What an MCAP recording's records are named and how its messages are laid out.

The names every side uses (the profile, the encodings, the ``handle.*`` metadata
records, the events channel), the structured dtype of a stream's message records (a
chunk of one channel decodes as one numpy array), and a stream's channel: its encoding
state and open chunk (see docs/format-mcap.md).
"""

from __future__ import annotations

import json
import struct
from dataclasses import dataclass, field

import numpy as np

from formats.frames import FrameBlock

from . import records
from .ros2_messages import CdrLayout
from .seq import SeqState

PROFILE = "ros2"
LIBRARY = "handle-acq"
SCHEMA_ENCODING = "ros2msg"
MESSAGE_ENCODING = "cdr"
META_HEADER = "handle.header"
META_CLOCK = "handle.clock"
META_FOOTER = "handle.footer"
META_EVENT = "handle.event"
# Events are also messages of one JSON channel with Foxglove's Log schema, so a
# viewer shows outages and notes on the timeline; the metadata records are what
# the reader takes (they are written at once and survive a cut file alike).
EVENTS_TOPIC = "/events"
EVENTS_SCHEMA = "foxglove.Log"
EVENTS_JSON_SCHEMA = json.dumps({
    "title": "foxglove.Log", "type": "object",
    "properties": {
        "timestamp": {"type": "object", "properties": {"sec": {"type": "integer"}, "nsec": {"type": "integer"}}},
        "level": {"type": "integer", "description": "1 debug, 2 info, 3 warning, 4 error, 5 fatal"},
        "message": {"type": "string"}, "name": {"type": "string"}, "file": {"type": "string"},
        "line": {"type": "integer"}, "kind": {"type": "string"}, "end_ns": {"type": ["integer", "null"]},
        "stream": {"type": "string"}, "detail": {"type": "object"},
    },
}).encode()
_PACK_MSG = struct.Struct("<IQQ").pack_into
_PACK_STAMP = struct.Struct("<II").pack_into


def record_dtype(lay: CdrLayout) -> np.dtype:
    """Structured dtype of one complete MCAP Message record of ``lay``'s stream."""
    base = records.RECORD_PREFIX + records.MESSAGE_FIXED
    fields = {
        "opcode": (np.dtype("u1"), 0),
        "length": (np.dtype("<u8"), 1),
        "channel_id": (np.dtype("<u2"), 9),
        "sequence": (np.dtype("<u4"), 11),
        "log_time": (np.dtype("<u8"), 15),
        "publish_time": (np.dtype("<u8"), 23),
        **lay.field_offsets(base),
    }
    return np.dtype(
        {
            "names": list(fields),
            "formats": [f[0] for f in fields.values()],
            "offsets": [f[1] for f in fields.values()],
            "itemsize": base + lay.size,
        }
    )


def metadata_json(obj: dict) -> dict[str, str]:
    """The string map of a handle.* metadata record: the object as JSON under ``json``."""
    return {"json": json.dumps(obj, separators=(",", ":"), sort_keys=True)}


@dataclass
class Channel:
    """Encoding state and the open chunk of one stream."""

    id: int
    stream: str
    layout: CdrLayout
    dtype: np.dtype
    template: np.ndarray  # one record's bytes (u1)
    parts: list[bytes | bytearray] = field(default_factory=list)
    times: list[np.ndarray | int] = field(default_factory=list)
    nbytes: int = 0
    opened: float = 0.0
    count: int = 0  # messages written in closed chunks
    raw_template: bytes = b""
    stamp_at: int = 0
    copy_at: int | None = None  # where the values go when they are the record's tail in catalog order
    pieces: list = field(default_factory=list)  # (record offset, DataField) for the other layouts
    width: int = 0
    single_times: bool = True  # the open chunk's times are all ints (per-frame writes)
    seq: SeqState = field(default_factory=SeqState)
    base: int | None = None  # exact seq of the open chunk's first message, when the rule cannot give it

    def encode(self, block: FrameBlock) -> np.ndarray:
        n = len(block)
        rec = np.empty(n, dtype=self.dtype)
        rec.view(np.uint8).reshape(n, self.dtype.itemsize)[...] = self.template
        t = block.t_ns
        rec["sequence"] = block.seq & 0xFFFFFFFF
        rec["log_time"] = t
        rec["publish_time"] = block.t_read_ns  # the read time (docs/time.md); log_time is the sample's instant
        sec, nsec = np.divmod(t, 1_000_000_000)
        rec["sec"] = sec  # int32 as in builtin_interfaces/Time: wraps after 2038, log_time does not
        rec["nanosec"] = nsec
        self.layout.fill(rec, block.values)
        return rec

    def encode_one(self, t: int, seq: int, values: np.ndarray, t_read: int) -> bytearray:
        """One message record as bytes, without numpy block machinery for the common layouts."""
        buf = bytearray(self.raw_template)
        sec, nsec = divmod(t, 1_000_000_000)
        _PACK_MSG(buf, 11, seq & 0xFFFFFFFF, t, t_read)
        _PACK_STAMP(buf, self.stamp_at, sec & 0xFFFFFFFF, nsec)
        if self.copy_at is not None:
            buf[self.copy_at : self.copy_at + len(self.template) - self.copy_at] = values.astype(
                self.layout.stream.dtype.newbyteorder("<"), copy=False
            ).tobytes()
        else:
            flat = values.reshape(-1)
            for off, f in self.pieces:
                v = flat[f.src] if f.scale is None else flat[f.src] * f.scale
                buf[off : off + v.size * f.dtype.itemsize] = v.astype(f.dtype.newbyteorder("<")).tobytes()
        return buf



def channel_metadata(lay: CdrLayout) -> dict[str, str]:
    spec = lay.stream
    return {
        "stream": spec.name,
        "dtype": spec.dtype.str,
        "shape": ",".join(map(str, spec.shape)),
        "units": lay.message_units,  # of the values in the messages (metres, w last for poses)
        "catalog_units": spec.units,  # of the values importers return (the catalog's)
        "rate_hz": repr(spec.rate_hz),
    }
