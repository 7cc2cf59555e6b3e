"""The XML file of a camera run: the per-frame index that ties each frame to its bytes.

The bytes live in the run's MCAP file beside it (named in the header's ``bytes``
element); each ``<f>`` line gives one frame's stream, instant, read time,
sequence number, size, key-frame flag and CRC-32 of its bytes. Lines are
collected and handed to the OS at least every ``flush_interval_s`` (1 s), so a
SIGKILL loses at most the last second; a reader takes every whole line of a cut
file. Layout: docs/format-xml.md, "Camera recordings"; schema ``frames.xsd``.
"""

from __future__ import annotations

import json
import os
import threading
import time
import weakref
from collections.abc import Iterable, Iterator
from xml.sax.saxutils import escape, quoteattr

import numpy as np
from lxml import etree

from acq_common.errors import CorruptRecordingError, FormatError
from formats.base import write_all
from formats.meta import ClockRecord, Event, Footer, StreamStats

from .frames import (
    INDEX_DTYPE,
    CameraHeader,
    EncodedBlock,
    EncodedFrame,
    FrameIndex,
    frame_crc,
    not_samples,
)

NS = "urn:handle-acq:frames:1"
ROOT = "frames"
FLUSH_INTERVAL_S = 1.0  # index lines reach the OS at least this often: what a crash can lose
_F_ATTRS = ("k", "t", "r", "q", "n", "key", "c")


def header_line(header: CameraHeader, bytes_file: str) -> str:
    info = "".join(f"<item key={quoteattr(k)}>{escape(str(v))}</item>" for k, v in header.device_info.items())
    streams = "".join(
        f"<stream id=\"{i}\" name={quoteattr(n)} encoding={quoteattr(header.encoding(n))}"
        + "".join(f" {k}={quoteattr(str(v))}" for k, v in sorted(header.sensors.get(n, {}).items()) if k != "encoding")
        + "/>" for i, n in enumerate(header.streams))
    attrs = " ".join(f"{k}={quoteattr(str(getattr(header, k)))}"
                     for k in ("device", "client_id", "session_id", "run_id", "host", "created_ns"))
    return (f"<header {attrs}><device_info>{info}</device_info>"
            f"<config>{escape(json.dumps(header.config, default=str))}</config><streams>{streams}</streams>"
            f"<bytes file={quoteattr(bytes_file)} schema=\"foxglove.CompressedImage\"/></header>\n")


class FramesXmlWriter:
    """Write the frame index of a camera run (thread-safe; a thread flushes every second)."""

    def __init__(self, path: str | os.PathLike, header: CameraHeader, *, bytes_file: str = "",
                 flush_interval_s: float = FLUSH_INTERVAL_S, background_flush: bool = True) -> None:
        self.path = os.fspath(path)
        self.header = header
        self.footer = Footer(streams={n: StreamStats() for n in header.streams})
        self._ids = {n: i for i, n in enumerate(header.streams)}
        self._lock = threading.Lock()
        self._lines: list[str] = []
        self._since = time.monotonic()  # when the oldest line waiting was added
        self._interval = float(flush_interval_s)
        self._closed = False
        self._f = open(self.path, "xb", buffering=0)
        bytes_file = bytes_file or os.path.splitext(os.path.basename(self.path))[0] + ".mcap"
        write_all(self._f, (f'<?xml version="1.0" encoding="UTF-8"?>\n<{ROOT} xmlns="{NS}" '
                            f'version="{header.format_version}">\n' + header_line(header, bytes_file)).encode())
        self._stop = threading.Event()
        if background_flush:
            threading.Thread(target=_flush_loop, args=(weakref.ref(self), self._stop, float(flush_interval_s)),
                             name="xml-frames-flush", daemon=True).start()

    def write(self, frame: EncodedFrame) -> None:
        """Index one frame (its bytes go to the MCAP file)."""
        k = self._ids.get(frame.stream)
        if k is None:
            raise FormatError(f"{self.path}: stream {frame.stream} is not in the header")
        line = (f'<f k="{k}" t="{frame.t_ns}" r="{frame.read_ns}" q="{frame.seq}" n="{len(frame.data)}" '
                f'key="{int(frame.key)}" c="{frame_crc(frame.data):08x}"/>\n')
        with self._lock:
            self._check_open()
            if not self._lines:
                self._since = time.monotonic()
            self._lines.append(line)
            self.footer.streams[frame.stream].add(frame.t_ns, frame.t_ns, 1)

    def write_block(self, block) -> None:
        """Index the frames of an :class:`~formats.camera.frames.EncodedBlock` (a recorder's cut)."""
        for f in block.frames:
            self.write(f)

    def flush_if_due(self) -> None:
        """Hand the lines to the OS once the oldest is ``flush_interval_s`` old (for a writer without its thread)."""
        with self._lock:
            if not self._closed and self._lines and time.monotonic() - self._since >= self._interval:
                self._drain()

    def drop_buffered(self) -> None:
        with self._lock:
            self._lines = []

    def add_clock(self, record: ClockRecord) -> None:
        with self._lock:
            self._check_open()
            self._lines.append(f"<clock>{escape(json.dumps(record.to_dict(), default=str))}</clock>\n")

    def add_event(self, event: Event) -> None:
        with self._lock:
            self._check_open()
            self._lines.append(f"<event>{escape(json.dumps(event.to_dict(), default=str))}</event>\n")
            self.footer.events += 1

    def flush(self) -> None:
        with self._lock:
            if not self._closed:
                self._drain()

    def close(self, *, dropped: int = 0, parse_errors: int = 0, closed: str = "clean", reason: str = "",
              rejected: dict[str, int] | None = None) -> None:
        with self._lock:
            if self._closed:
                return
            self._stop.set()
            try:
                self.footer.dropped, self.footer.parse_errors = dropped, parse_errors
                self.footer.rejected = {k: int(v) for k, v in (rejected or {}).items() if v}
                self.footer.closed, self.footer.reason = closed, reason
                self._lines.append(f"<footer>{escape(json.dumps(self.footer.to_dict(), default=str))}</footer>\n"
                                   f"</{ROOT}>\n")
                self._drain()
            finally:
                self._closed = True
                self._f.close()

    def _drain(self) -> None:
        if self._lines:
            data, self._lines = "".join(self._lines).encode(), []
            write_all(self._f, data)

    def _check_open(self) -> None:
        if self._closed:
            raise FormatError(f"{self.path}: writer is closed")


def _flush_loop(ref: weakref.ref[FramesXmlWriter], stop: threading.Event, interval: float) -> None:
    while not stop.wait(interval / 2):
        w = ref()
        if w is None:
            return
        try:
            w.flush()
        except (OSError, FormatError):
            return
        del w


class FramesXmlReader:
    """The frame index of a camera XML file: ``header``, ``index()``, ``events``, ``clock``,
    ``footer`` (None: cut), ``problems``, ``bytes_file`` (the MCAP holding the bytes)."""

    def __init__(self, path: str | os.PathLike, *, strict: bool = True) -> None:
        self.path = os.fspath(path)
        self.strict = strict
        self.problems: list[str] = []
        self.events: list[Event] = []
        self.clock: list[ClockRecord] = []
        self.footer: Footer | None = None
        self._rows: dict[str, list[tuple]] = {}
        with open(self.path, "rb") as f:
            lines = f.read().split(b"\n")
        self._parse(lines)

    def close(self) -> None:
        pass

    def __enter__(self) -> FramesXmlReader:
        return self

    def __exit__(self, *exc) -> None:
        pass

    def _parse(self, lines: list[bytes]) -> None:
        if len(lines) < 3 or f'xmlns="{NS}"'.encode() not in lines[1]:
            raise FormatError(f"{self.path}: not a camera index file (no <{ROOT} xmlns=\"{NS}\">)")
        head = _element(lines[2])
        if head is None or etree.QName(head).localname != "header":
            raise FormatError(f"{self.path}: no header on line 3")
        self._read_header(head)
        complete = lines[-1] == b""  # the file ends with a newline: its last line is whole
        body = lines[3:-1] if complete else lines[3:]
        if not complete and lines[-1]:
            self.problems.append(f"line {len(lines)}: cut (the file ends inside it): skipped")
            body = lines[3:-1]
        for no, line in enumerate(body, start=4):
            self._line(no, line)

    def _read_header(self, el: etree._Element) -> None:
        q = f"{{{NS}}}"
        info = {i.get("key"): i.text or "" for i in el.iter(q + "item")}
        streams, sensors = [], {}
        for s in el.iter(q + "stream"):
            streams.append(s.get("name"))
            sensors[s.get("name")] = {k: _num(v) for k, v in s.attrib.items() if k not in ("id", "name")}
        self.stream_names = streams
        cfg = el.find(q + "config")
        self.bytes_file = el.find(q + "bytes").get("file")
        self.header = CameraHeader(
            device=el.get("device"), streams=streams, sensors=sensors, client_id=el.get("client_id"),
            session_id=el.get("session_id"), run_id=el.get("run_id"), device_info=info,
            config=json.loads(cfg.text or "{}") if cfg is not None else {}, host=el.get("host"),
            created_ns=int(el.get("created_ns")))

    def _line(self, no: int, line: bytes) -> None:
        if line.startswith(b"<f "):
            el = _element(line)
            if el is None:
                return self._bad(no, "not a frame index line", line)
            try:
                a = [int(el.get(k), 16) if k == "c" else int(el.get(k)) for k in _F_ATTRS]
                name = self.stream_names[a[0]]
            except (AttributeError, TypeError, ValueError, IndexError):
                return self._bad(no, "not a frame index line", line)
            self._rows.setdefault(name, []).append(tuple(a[1:]))
            return
        el = _element(line)
        tag, text = (etree.QName(el).localname, el.text) if el is not None else ("", "")
        try:
            if tag == "event":
                self.events.append(Event.from_dict(json.loads(text)))
            elif tag == "clock":
                self.clock.append(ClockRecord.from_dict(json.loads(text)))
            elif tag == "footer":
                self.footer = Footer.from_dict(json.loads(text))
            elif line.strip() != f"</{ROOT}>".encode():
                self._bad(no, "unknown line", line)
        except (TypeError, ValueError) as exc:
            self._bad(no, f"bad {tag}: {exc}", line)

    def _bad(self, no: int, why: str, line: bytes) -> None:
        msg = f"line {no}: {why}: {line[:80]!r}"
        if self.strict:
            raise CorruptRecordingError(f"{self.path}: {msg}")
        self.problems.append(msg)

    def load(self):
        """Refused with a clear error: a camera recording has frames, not the samples a Recording holds."""
        raise not_samples(self.path, "importers.load")

    def blocks(self) -> Iterator[EncodedBlock]:
        """Each stream's index as a block without bytes (what a recorder counts a file by)."""
        for name, idx in self.index().items():
            if len(idx):
                r = idx.rows
                yield EncodedBlock(name, r["t_ns"].astype(np.int64), r["seq"].astype(np.int64),
                                   r["t_read_ns"].astype(np.int64))

    def index(self) -> dict[str, FrameIndex]:
        """Each stream's index rows (``INDEX_DTYPE``), in file order."""
        out = {}
        for name in self.stream_names:
            rows = self._rows.get(name, [])
            out[name] = FrameIndex(name, np.array(rows, dtype=INDEX_DTYPE) if rows else np.zeros(0, INDEX_DTYPE))
        return out


def _element(line: bytes) -> etree._Element | None:
    try:
        return etree.fromstring(line.replace(b"<", f'<x:wrap xmlns:x="{NS}" xmlns="{NS}"><'.encode(), 1)
                                + b"</x:wrap>")[0]
    except (etree.XMLSyntaxError, IndexError):
        return None


def _num(v: str):
    try:
        return int(v)
    except ValueError:
        return v


def rows(frames: Iterable[EncodedFrame]) -> np.ndarray:
    """Index rows of frames (what the XML says of them), to compare with a file's index."""
    return np.array([(f.t_ns, f.read_ns, f.seq, len(f.data), int(f.key), frame_crc(f.data)) for f in frames],
                    dtype=INDEX_DTYPE)
