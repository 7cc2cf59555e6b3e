"""The annotation dictionary: which labels an annotator may give, and the key that gives each.

A dictionary is a TOML file (``[[label]]`` tables) or a JSON file
(``{"labels": [{...}, ...]}``); every entry has ``name`` (the label as stored,
letters, digits, ``_ . -``), ``key`` (one character, its keyboard shortcut),
and optionally ``kind`` (``interval``, the default, or ``instant``), ``group``
and ``description``. Names and keys are unique; an entry that breaks a rule
is refused with the file and the line it starts on.

The default, ``formats/data/label_dictionary.toml`` (package data), holds the
grasp primitives of the grasp model (:data:`formats.regions.PRIMITIVES`), the
in-hand manipulation categories and two instant events.
"""

from __future__ import annotations

import json
import os
import tomllib
from dataclasses import dataclass
from importlib import resources
from typing import Any

from acq_common.errors import LabelError, ProtocolError
from acq_common.messages import check_name

DEFAULT_FILE = "label_dictionary.toml"
KINDS = ("interval", "instant")
FIELDS = {"name", "key", "kind", "group", "description"}


@dataclass(frozen=True)
class LabelEntry:
    """One label of a dictionary, with its shortcut key."""

    name: str
    key: str
    kind: str = "interval"
    group: str = ""
    description: str = ""


@dataclass(frozen=True)
class LabelDictionary:
    """The labels of a dictionary file, in the file's order."""

    entries: tuple[LabelEntry, ...]
    source: str

    def names(self) -> tuple[str, ...]:
        return tuple(e.name for e in self.entries)

    def by_key(self, key: str) -> LabelEntry:
        for e in self.entries:
            if e.key == key:
                return e
        raise LabelError(f"{self.source}: no label has the key {key!r}")

    def get(self, name: str) -> LabelEntry | None:
        return next((e for e in self.entries if e.name == name), None)

    def to_json(self) -> dict[str, Any]:
        """The dictionary as the browser page and ``--json`` outputs carry it."""
        return {"source": self.source, "labels": [e.__dict__ for e in self.entries]}


def load_dictionary(path: str | os.PathLike | None = None) -> LabelDictionary:
    """Read and check a dictionary file (TOML or JSON, by suffix); ``None``: the shipped default."""
    if path is None:
        where = f"formats/data/{DEFAULT_FILE}"
        text = resources.files("formats").joinpath("data", DEFAULT_FILE).read_text(encoding="utf-8")
    else:
        where = os.fspath(path)
        try:
            with open(where, encoding="utf-8") as f:
                text = f.read()
        except OSError as exc:
            raise LabelError(f"{where}: cannot read the label dictionary: {exc.strerror}") from exc
    items = _parse_json(text, where) if where.lower().endswith(".json") else _parse_toml(text, where)
    return LabelDictionary(_check(items, text, where), where)


def _parse_toml(text: str, where: str) -> list[Any]:
    try:
        doc = tomllib.loads(text)
    except tomllib.TOMLDecodeError as exc:
        raise LabelError(f"{where}: not valid TOML ({exc})") from exc
    if set(doc) - {"label"} or not isinstance(doc.get("label"), list):
        raise LabelError(f"{where}: a label dictionary is a list of [[label]] tables "
                         f"(found: {', '.join(sorted(doc)) or 'nothing'})")
    return doc["label"]


def _parse_json(text: str, where: str) -> list[Any]:
    try:
        doc = json.loads(text)
    except json.JSONDecodeError as exc:
        raise LabelError(f"{where}: line {exc.lineno}: not valid JSON ({exc.msg})") from exc
    if not isinstance(doc, dict) or set(doc) - {"labels"} or not isinstance(doc.get("labels"), list):
        raise LabelError(f"{where}: a label dictionary is an object {{\"labels\": [...]}}")
    return doc["labels"]


def _entry_lines(text: str) -> list[int]:
    """The line (1-based) each entry starts on: a ``[[label]]`` header, or a JSON object's ``"name"``."""
    lines = text.splitlines()
    heads = [i + 1 for i, ln in enumerate(lines) if ln.strip().startswith("[[label]]")]
    return heads or [i + 1 for i, ln in enumerate(lines) if '"name"' in ln]


def _check(items: list[Any], text: str, where: str) -> tuple[LabelEntry, ...]:
    starts = _entry_lines(text)
    entries: list[LabelEntry] = []
    seen_names: dict[str, int] = {}
    seen_keys: dict[str, int] = {}
    for i, item in enumerate(items):
        line = starts[i] if i < len(starts) else 0
        at = f"{where}: line {line}" if line else f"{where}: label {i + 1}"
        entry = _entry(item, at)
        for value, seen, what in ((entry.name, seen_names, "name"), (entry.key, seen_keys, "key")):
            if value in seen:
                raise LabelError(f"{at}: the {what} {value!r} is already used by the label on line {seen[value]}")
            seen[value] = line
        entries.append(entry)
    if not entries:
        raise LabelError(f"{where}: the dictionary has no labels")
    return tuple(entries)


def _entry(item: Any, at: str) -> LabelEntry:
    if not isinstance(item, dict):
        raise LabelError(f"{at}: a label is a table with name and key, not {item!r}")
    if set(item) - FIELDS:
        raise LabelError(f"{at}: unknown field(s) {', '.join(sorted(set(item) - FIELDS))} "
                         f"(fields: {', '.join(sorted(FIELDS))})")
    for field in ("name", "key"):
        if not isinstance(item.get(field), str):
            raise LabelError(f"{at}: a label needs a {field} (text)")
    try:
        name = check_name(item["name"], "label")
    except ProtocolError as exc:
        raise LabelError(f"{at}: {exc}") from exc
    key = item["key"]
    if len(key) != 1 or not key.isprintable() or key.isspace():
        raise LabelError(f"{at}: the key of {name!r} must be one printable character, not {key!r}")
    kind = item.get("kind", "interval")
    if kind not in KINDS:
        raise LabelError(f"{at}: the kind of {name!r} must be one of {', '.join(KINDS)}, not {kind!r}")
    return LabelEntry(name, key, kind, str(item.get("group", "")), str(item.get("description", "")))
