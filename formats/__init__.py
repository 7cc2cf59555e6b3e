"""Recording formats: the stream catalog, and XML and MCAP writers and readers.

Formats are listed in one table and imported lazily, so that importing the
catalog does not pull in lxml or mcap.
"""

from __future__ import annotations

import importlib
import os

from acq_common.errors import (
    CorruptRecordingError,
    FormatError,
    HandleError,
    TruncatedRecordingError,
    UnknownFormatError,
    UnknownStreamError,
)

from .catalog import DEVICES, STREAMS, StreamSpec, device_streams, stream
from .export import table_format
from .frames import Frame, FrameBlock
from .meta import ClockRecord, Footer, Header
from .recording import Recording, StreamData

# format name -> (module, writer class, reader class, file suffix)
FORMATS: dict[str, tuple[str, str, str, str]] = {
    "xml": ("formats.xml.io", "XmlWriter", "XmlReader", ".xml"),
    "mcap": ("formats.mcap.io", "McapWriter", "McapReader", ".mcap"),
}
# A camera run's files (encoded frames), in the same two formats: told from the others by
# content (formats.camera.files.sniff), written for a header of kind "frames".
FRAME_FORMATS: dict[str, tuple[str, str, str, str]] = {
    "frames-xml": ("formats.camera.formats", "FramesXmlWriter", "FramesXmlReader", ".xml"),
    "frames-mcap": ("formats.camera.formats", "FramesMcapWriter", "FramesMcapReader", ".mcap"),
}
_MAGIC = {b"\x89MCAP": "mcap", b"<?xml": "xml", b"<recording": "xml"}


def format_for_suffix(path: str | os.PathLike) -> str:
    suffix = os.path.splitext(os.fspath(path))[1].lower()
    for name, (_, _, _, sfx) in FORMATS.items():
        if suffix == sfx:
            return name
    raise UnknownFormatError(f"{os.fspath(path)}: cannot tell the format from suffix {suffix!r} (use .xml or .mcap)")


def detect_format(path: str | os.PathLike) -> str:
    """Recognise a recording by its first bytes, falling back to the suffix."""
    try:
        with open(path, "rb") as f:
            head = f.read(64).lstrip(b"\xef\xbb\xbf \t\r\n")
    except OSError as exc:
        raise FormatError(f"{os.fspath(path)}: cannot open: {exc.strerror}") from exc
    for magic, name in _MAGIC.items():
        if head.startswith(magic):
            from .camera.files import sniff

            return sniff(path) or name
    if not head:
        raise UnknownFormatError(f"{os.fspath(path)}: file is empty")
    table = table_format(path)
    if table:
        raise UnknownFormatError(f"{os.fspath(path)}: a {table} table exported from a recording, not a recording "
                                 f"(pandas reads it; importers.load loads it back)")
    raise UnknownFormatError(f"{os.fspath(path)}: not an XML or MCAP recording (starts with {head[:8]!r})")


def _load(fmt: str, which: int):
    module, writer, reader, _ = FORMATS.get(fmt) or FRAME_FORMATS[fmt]
    mod = importlib.import_module(module)
    return getattr(mod, writer if which == 0 else reader)


def open_writer(path: str | os.PathLike, header: Header, *, fmt: str | None = None, **options):
    """A writer for ``path``, chosen by ``fmt`` or the file suffix (and the header's kind: a
    camera's CameraHeader gets the writers of encoded frames)."""
    fmt = fmt or format_for_suffix(path)
    if getattr(header, "kind", "") == "frames" and not fmt.startswith("frames-"):
        fmt = "frames-" + fmt
    return _load(fmt, 0)(path, header, **options)


def preload(*fmts: str) -> None:
    """Import the modules of these formats now (all when none are named), not at the first open.

    A client does this when it starts, so that nothing is imported during a run: its first
    prepare would otherwise compile the writers, while hundreds of clients start at once."""
    for fmt in fmts or tuple(FORMATS):
        _load(fmt, 0)


def open_reader(path: str | os.PathLike, *, strict: bool = True):
    """A reader for ``path``, chosen by the file's content."""
    return _load(detect_format(path), 1)(path, strict=strict)


def validate(path: str | os.PathLike) -> list[str]:
    """Every problem found in a recording file (XSD for XML; CRCs, indexes, summary for MCAP); [] when valid."""
    fmt = detect_format(path)
    return importlib.import_module((FORMATS.get(fmt) or FRAME_FORMATS[fmt])[0]).validate(os.fspath(path))


__all__ = [
    "DEVICES", "STREAMS", "StreamSpec", "device_streams", "stream",
    "HandleError", "FormatError", "UnknownFormatError", "UnknownStreamError",
    "CorruptRecordingError", "TruncatedRecordingError",
    "Frame", "FrameBlock", "ClockRecord", "Footer", "Header", "Recording", "StreamData",
    "FORMATS", "format_for_suffix", "detect_format", "open_writer", "open_reader", "preload", "validate",
]
