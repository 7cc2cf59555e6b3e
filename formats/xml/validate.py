"""Validation of an XML recording: the schema (formats/xml/recording.xsd), then a full read."""

from __future__ import annotations

import os
import re
from importlib import resources

from lxml import etree

from acq_common.errors import FormatError

from .reader import XmlReader


def schema_path() -> str:
    """Path of formats/xml/recording.xsd (package data)."""
    return str(resources.files("formats.xml").joinpath("recording.xsd"))


_SCHEMA: etree.XMLSchema | None = None


def _schema() -> etree.XMLSchema:
    global _SCHEMA
    if _SCHEMA is None:
        _SCHEMA = etree.XMLSchema(etree.parse(schema_path()))
    return _SCHEMA


def validate(path: str | os.PathLike) -> list[str]:
    """Every problem of a file; an empty list means valid.

    Two checks: the schema (formats/xml/recording.xsd; each problem names the
    file and line, like ``xmllint --schema`` does, which stops at the first
    well-formedness error), then a full read that lists every damaged line and
    every block failing its checksum.
    """
    path = os.fspath(path)
    if not os.access(path, os.R_OK):
        return [f"{path}: cannot read: {'no such file' if not os.path.exists(path) else 'permission denied'}"]
    problems = _schema_problems(path)
    try:
        reader = XmlReader(path, strict=False)
    except FormatError as exc:
        return problems + [_PROBLEM_AT.sub(_at_line, str(exc), count=1)]
    with reader:
        for _ in reader.blocks():
            pass
    malformed = any("not well-formed XML" in p for p in problems)
    for text in reader.problems:
        if malformed and "truncated recording" in text:
            continue  # the parser's error already says where the file stops making sense
        problems.append(_PROBLEM_AT.sub(_at_line, text, count=1))
    return problems


# a reader's "PATH: line N: ...", "PATH: lines N-M: ..." or "PATH at line N: ..." as
# "PATH:N: ...", the form xmllint and editors jump to
_PROBLEM_AT = re.compile(r"^(.*?)(?:: lines? | at line )(\d+)(?:-\d+)?: (?=.)")


def _at_line(m: re.Match) -> str:
    return f"{m.group(1)}:{m.group(2)}: "


def _schema_problems(path: str) -> list[str]:
    try:
        doc = etree.parse(path, etree.XMLParser(huge_tree=True, remove_blank_text=False))
    except etree.XMLSyntaxError as exc:
        return [f"{path}:{exc.lineno}: not well-formed XML: {exc.msg}"]
    except OSError as exc:
        return [f"{path}: cannot read: {exc}"]
    if _schema().validate(doc):
        return []
    return [f"{path}:{e.line}: {e.message}" for e in _schema().error_log]
