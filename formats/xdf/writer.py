"""An XDF 1.0 writer (the format's specification: github.com/sccn/xdf, "Specifications").

A file is ``XDF:`` and a sequence of chunks: a variable-length size (one byte saying how
many bytes hold it: 1, 4 or 8, then the size, little-endian), a 2-byte tag and the
content. Tags used here: 1 FileHeader (XML), 2 StreamHeader (stream id + XML),
3 Samples (stream id, a variable-length sample count, then per sample a time-stamp
byte count (8), the time stamp as float64 seconds, and the values little-endian), and
4 ClockOffset (stream id, collection time and offset, float64 seconds: what LabRecorder
writes for a stream from another computer) and 6 StreamFooter (stream id + XML). String
values are each a variable-length byte count and UTF-8 bytes. handle's own exports write
no clock offsets: their time stamps are already on one clock (named in each stream
header, see importers/xdf.py).
"""

from __future__ import annotations

import os
import struct
from dataclasses import dataclass, field
from xml.sax.saxutils import escape

import numpy as np

from acq_common.errors import FormatError

MAGIC = b"XDF:"
TAG_FILE_HEADER, TAG_STREAM_HEADER, TAG_SAMPLES, TAG_CLOCK_OFFSET, TAG_STREAM_FOOTER = 1, 2, 3, 4, 6
# numpy dtype -> XDF channel_format
XDF_FORMATS = {"float32": "float32", "float64": "double64", "int8": "int8", "int16": "int16",
               "int32": "int32", "int64": "int64"}
SAMPLES_PER_CHUNK = 1000  # samples of one stream per Samples chunk


def varlen(n: int) -> bytes:
    """XDF's variable-length integer: 1, 4 or 8 bytes, preceded by that count."""
    if n < 256:
        return struct.pack("<BB", 1, n)
    if n < 1 << 32:
        return struct.pack("<BI", 4, n)
    return struct.pack("<BQ", 8, n)


def chunk(tag: int, content: bytes) -> bytes:
    return varlen(len(content) + 2) + struct.pack("<H", tag) + content


def xml_element(name: str, value) -> str:
    """``<name>value</name>``; a dict value nests, a list value repeats the element."""
    if isinstance(value, dict):
        return f"<{name}>" + "".join(xml_element(k, v) for k, v in value.items()) + f"</{name}>"
    if isinstance(value, list):
        return "".join(xml_element(name, v) for v in value)
    return f"<{name}>{escape(str(value))}</{name}>"


@dataclass
class XdfStream:
    """One stream of an XDF file: its LSL-style info, and what was written of it."""

    name: str
    type: str
    channel_format: str  # an XDF channel_format (float32, double64, ..., string)
    channels: list[dict[str, str]]  # per channel: label, unit, type
    nominal_srate: float
    source_id: str = ""
    desc: dict = field(default_factory=dict)  # more of the header's <desc> (beside <channels>)
    count: int = 0
    first: float | None = None
    last: float | None = None

    def header_xml(self) -> str:
        info = {"name": self.name, "type": self.type, "channel_count": len(self.channels),
                "nominal_srate": repr(float(self.nominal_srate)), "channel_format": self.channel_format,
                "source_id": self.source_id, "version": "1.1", "created_at": "0",
                "desc": {"channels": {"channel": self.channels}, **self.desc}}
        return '<?xml version="1.0"?>' + xml_element("info", info)

    def footer_xml(self) -> str:
        info = {"first_timestamp": repr(self.first or 0.0), "last_timestamp": repr(self.last or 0.0),
                "sample_count": self.count, "clock_offsets": ""}
        return '<?xml version="1.0"?>' + xml_element("info", info)


class XdfWriter:
    """Write streams to an XDF file: ``add_stream``, then ``write_numeric``/``write_strings``, ``close``."""

    def __init__(self, path: str | os.PathLike, file_info: dict | None = None) -> None:
        self.path = os.fspath(path)
        try:
            self._f = open(self.path, "wb")
        except OSError as exc:
            raise FormatError(f"{self.path}: cannot create: {exc.strerror}") from exc
        self.streams: list[XdfStream] = []
        header = '<?xml version="1.0"?>' + xml_element("info", {"version": "1.0", **(file_info or {})})
        self._f.write(MAGIC + chunk(TAG_FILE_HEADER, header.encode()))

    def add_stream(self, stream: XdfStream) -> int:
        """Declare a stream; returns its id (1, 2, ...)."""
        self.streams.append(stream)
        sid = len(self.streams)
        self._f.write(chunk(TAG_STREAM_HEADER, struct.pack("<I", sid) + stream.header_xml().encode()))
        return sid

    def write_numeric(self, sid: int, t_s: np.ndarray, values: np.ndarray) -> None:
        """Samples of a numeric stream: ``t_s`` (n,) seconds, ``values`` (n, channels)."""
        st = self.streams[sid - 1]
        fmt = {v: k for k, v in XDF_FORMATS.items()}[st.channel_format]
        values = np.asarray(values).reshape(len(t_s), -1)
        rec = np.dtype([("n", "u1"), ("t", "<f8"), ("v", np.dtype(fmt).newbyteorder("<"), (values.shape[1],))])
        for i in range(0, len(t_s), SAMPLES_PER_CHUNK):
            part = slice(i, i + SAMPLES_PER_CHUNK)
            arr = np.empty(len(t_s[part]), dtype=rec)
            arr["n"], arr["t"], arr["v"] = 8, t_s[part], values[part]
            self._samples(sid, len(arr), arr.tobytes())
        self._note(st, t_s)

    def write_strings(self, sid: int, t_s: list[float], values: list[str]) -> None:
        """Samples of a one-channel string stream (markers)."""
        st = self.streams[sid - 1]
        for i in range(0, len(t_s), SAMPLES_PER_CHUNK):
            body = b"".join(struct.pack("<Bd", 8, t) + varlen(len(b)) + b
                            for t, b in zip(t_s[i:i + SAMPLES_PER_CHUNK],
                                            (v.encode("utf-8") for v in values[i:i + SAMPLES_PER_CHUNK])))
            self._samples(sid, len(t_s[i:i + SAMPLES_PER_CHUNK]), body)
        self._note(st, t_s)

    def write_clock_offset(self, sid: int, collection_time_s: float, offset_s: float) -> None:
        """A measured offset of a stream's clock (add it to the stream's stamps at that time)."""
        self._f.write(chunk(TAG_CLOCK_OFFSET, struct.pack("<Idd", sid, collection_time_s, offset_s)))

    def _samples(self, sid: int, n: int, body: bytes) -> None:
        self._f.write(chunk(TAG_SAMPLES, struct.pack("<I", sid) + varlen(n) + body))

    @staticmethod
    def _note(st: XdfStream, t_s) -> None:
        if len(t_s):
            st.first = float(t_s[0]) if st.first is None else st.first
            st.last = float(t_s[-1])
            st.count += len(t_s)

    def close(self) -> None:
        if self._f.closed:
            return
        for sid, st in enumerate(self.streams, 1):
            self._f.write(chunk(TAG_STREAM_FOOTER, struct.pack("<I", sid) + st.footer_xml().encode()))
        self._f.close()

    def __enter__(self) -> "XdfWriter":
        return self

    def __exit__(self, *exc) -> None:
        self.close()
