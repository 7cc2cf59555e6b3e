"""The XML recording format: writer, streaming reader and schema validation.

The structure is described in docs/format-xml.md and formats/xml/recording.xsd.
After the header, the file has exactly one element per line (a sample
``<s>``, a ``<clock>`` or ``<event>`` record, a ``<sum>`` checksum, then the
footer), so it is written incrementally, read line by line with numpy
decoding a block of samples at a time, and after a crash or damage every
intact line still imports.

Every batch of lines the writer hands to the OS is sealed by a ``<sum>`` line:
the number of lines since the previous seal and the CRC-32 of their bytes.
A reader recomputes both, so a changed digit that still parses is found too
(format 1.1; files of 1.0 have no seals and read as before).

This module is the format's public surface (the row of ``formats.FORMATS``); the
implementation lives in :mod:`formats.xml.writer`, :mod:`formats.xml.reader` and
:mod:`formats.xml.validate`, with their parts in :mod:`formats.xml.block` (block
decoding), :mod:`formats.xml.codec` (values), :mod:`formats.xml.meta` (metadata
elements), :mod:`formats.xml.lines` and :mod:`formats.xml.gather` (the reader's buffers).
"""

from __future__ import annotations

from .reader import XmlReader
from .validate import schema_path, validate
from .writer import XmlWriter

__all__ = ["XmlWriter", "XmlReader", "validate", "schema_path"]
