"""Both files of a camera run, written together; and what ``inspect``/``validate`` say of them."""

from __future__ import annotations

import os
from typing import Any

import numpy as np
from lxml import etree

from acq_common.errors import FormatError

from .frames import CameraHeader, EncodedFrame
from .mcap_frames import LIBRARY, FramesMcapWriter
from .mcap_read import FramesMcapReader
from .mcap_read import validate as validate_mcap
from .xml_index import NS, FramesXmlReader, FramesXmlWriter, rows

SNIFF_BYTES = 512


class CameraFiles:
    """The XML index and the MCAP bytes of one camera run (``stem`` + ``.xml``/``.mcap``)."""

    def __init__(self, stem: str | os.PathLike, header: CameraHeader, *, background_flush: bool = True) -> None:
        stem = os.fspath(stem)
        self.paths = {".xml": stem + ".xml", ".mcap": stem + ".mcap"}
        self.mcap = FramesMcapWriter(self.paths[".mcap"], header, background_flush=background_flush)
        try:
            self.xml = FramesXmlWriter(self.paths[".xml"], header, bytes_file=os.path.basename(self.paths[".mcap"]),
                                       background_flush=background_flush)
        except BaseException:
            self.mcap.close(closed="error", reason="the XML index could not be created")
            raise
        self.writers = (self.mcap, self.xml)

    def write(self, frame: EncodedFrame) -> None:
        for w in self.writers:
            w.write(frame)

    def add_event(self, event) -> None:
        for w in self.writers:
            w.add_event(event)

    def add_clock(self, record) -> None:
        for w in self.writers:
            w.add_clock(record)

    def flush(self) -> None:
        for w in self.writers:
            w.flush()

    def close(self, **footer: Any) -> None:
        for w in self.writers:
            w.close(**footer)

    def __enter__(self) -> CameraFiles:
        return self

    def __exit__(self, *exc) -> None:
        self.close(closed="clean" if exc[0] is None else "error")


def sniff(path: str | os.PathLike) -> str | None:
    """``"frames-xml"``/``"frames-mcap"`` for a camera recording, else None (from its first bytes)."""
    try:
        with open(path, "rb") as f:
            head = f.read(SNIFF_BYTES)
    except OSError:
        return None
    if head.startswith(b"\x89MCAP") and LIBRARY.encode() in head[:64]:
        return "frames-mcap"
    if f'<frames xmlns="{NS}"'.encode() in head:
        return "frames-xml"
    return None


def open_camera_reader(path: str | os.PathLike, *, strict: bool = True):
    kind = sniff(path)
    if kind == "frames-mcap":
        return FramesMcapReader(path, strict=strict)
    if kind == "frames-xml":
        return FramesXmlReader(path, strict=strict)
    raise FormatError(f"{os.fspath(path)}: not a camera recording")


def validate_xml(path: str | os.PathLike) -> list[str]:
    """The XSD check of a camera index, and every index row against the bytes in its MCAP file."""
    path = os.fspath(path)
    out = _schema_problems(path)
    try:
        r = FramesXmlReader(path, strict=False)
    except FormatError as exc:
        return out + [str(exc)]
    out += r.problems
    if r.footer is None:
        out.append("no footer: the file was not closed (cut by a crash?)")
    out += check_bytes(r, os.path.join(os.path.dirname(path), r.bytes_file))
    return out


def check_bytes(r: FramesXmlReader, mcap_path: str) -> list[str]:
    """Problems of the index ``r`` against the frames in ``mcap_path`` (size, CRC, instant, per seq)."""
    if not os.path.exists(mcap_path):
        return [f"the frame bytes file {os.path.basename(mcap_path)} is missing"]
    out = []
    with FramesMcapReader(mcap_path, strict=False) as m:
        got: dict[str, dict[int, np.void]] = {}
        for f in m.frames():
            got.setdefault(f.stream, {})[f.seq & 0xFFFFFFFF] = rows([f])[0]
    for name, idx in r.index().items():
        have = got.get(name, {})
        for row in idx.rows:
            b = have.get(int(row["seq"]) & 0xFFFFFFFF)
            if b is None:
                out.append(f"{name} frame seq {row['seq']}: indexed, not in {os.path.basename(mcap_path)}")
            elif (b["size"], b["crc"], b["t_ns"]) != (row["size"], row["crc"], row["t_ns"]):
                out.append(f"{name} frame seq {row['seq']}: its bytes do not match the index (size, CRC or t_ns)")
    return out


def _schema_problems(path: str) -> list[str]:
    schema = etree.XMLSchema(etree.parse(os.path.join(os.path.dirname(__file__), "frames.xsd")))
    try:
        doc = etree.parse(path)
    except etree.XMLSyntaxError as exc:
        return [f"not well-formed XML: {exc}"]
    if schema.validate(doc):
        return []
    return [f"line {e.line}: {e.message}" for e in schema.error_log]


def validate(path: str | os.PathLike) -> list[str]:
    """Every problem of a camera recording file; [] when valid."""
    kind = sniff(path)
    if kind == "frames-mcap":
        return validate_mcap(path)
    if kind == "frames-xml":
        return validate_xml(path)
    return [f"{os.fspath(path)}: not a camera recording"]
