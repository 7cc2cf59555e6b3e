"""The XML recording format (docs/format-xml.md): writer, streaming reader, schema validation.

Public surface: :mod:`formats.xml.io` (``XmlWriter``, ``XmlReader``, ``validate``);
the other modules are its parts (block decoding, value codec, metadata elements).
"""
