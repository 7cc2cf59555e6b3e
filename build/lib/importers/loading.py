"""Load one recording file into a :class:`formats.Recording`."""

from __future__ import annotations

import os

import formats
from acq_common.errors import FormatError
from formats.export import read_table, table_format
from formats.recording import Recording


def load(path: str | os.PathLike, *, strict: bool = True) -> Recording:
    """Read an XML or MCAP recording, or a CSV/Parquet export of one (recognised by
    content, not suffix).

    Returns a :class:`formats.Recording`: ``.device``, ``.meta`` (header,
    clock records, footer), ``.streams[name]`` with ``t_ns`` (int64),
    ``seq``, ``values`` (one row per sample, catalog dtype) and ``channels``,
    and ``.to_pandas()``.

    With ``strict=True`` damaged input raises
    :class:`formats.CorruptRecordingError` (or its subclass
    :class:`formats.TruncatedRecordingError` for a file cut before its
    footer), whose message names the file and the position. With
    ``strict=False`` every intact sample is imported and what was lost is
    described in ``recording.problems``.
    """
    path = os.fspath(path)
    if os.path.isdir(path):
        raise FormatError(f"{path}: is a folder, not a recording (use importers.load_session for a session folder)")
    if table_format(path) is not None:
        return read_table(path)  # a table export is complete by construction: nothing to be strict about
    with formats.open_reader(path, strict=strict) as reader:
        return reader.load()
