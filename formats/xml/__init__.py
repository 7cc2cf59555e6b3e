"""The XML recording format (docs/format-xml.md): writer, streaming reader, schema validation.

Public surface: :mod:`formats.xml.io` (``XmlWriter``, ``XmlReader``, ``validate``);
it re-exports :mod:`formats.xml.writer`, :mod:`formats.xml.reader` and
:mod:`formats.xml.validate`; the other modules are their parts (block decoding, value
codec, metadata elements, the reader's line and sample buffers).
"""
