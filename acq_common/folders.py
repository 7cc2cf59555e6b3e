"""The session and run folder layout, as one rule for every side.

A session is a folder ``<data>/<session>/`` holding the coordinator's manifest
``session.json`` and one folder per run, ``run-NNN`` (the number zero-padded to
at least three digits, 1..999999). A client's files of a run are
``run-NNN/<client>.xml`` and ``run-NNN/<client>.mcap``, on the client's own disk
and, after collection, in the coordinator's session folder. The clients, the
coordinator, the importers and the replay all name and find folders here.
"""

from __future__ import annotations

import os
import re

from acq_common.errors import ProtocolError

MANIFEST = "session.json"
MAX_RUN = 999_999
RUN_DIR_RE = re.compile(r"run-(\d{3,6})")
RECORDING_SUFFIXES = (".xml", ".mcap")


def run_dir(number: int) -> str:
    """Folder name of a run number: ``run-001``."""
    if not isinstance(number, int) or isinstance(number, bool) or not 1 <= number <= MAX_RUN:
        raise ProtocolError(f"run number must be an integer 1..{MAX_RUN}, not {number!r}")
    return f"run-{number:03d}"


def run_number(name: str) -> int | None:
    """The run number a folder name stands for, or None if it is not a run folder."""
    m = RUN_DIR_RE.fullmatch(name)
    number = int(m.group(1)) if m else 0
    return number if 1 <= number <= MAX_RUN else None


def find_runs(folder: str) -> dict[int, str]:
    """Run number -> run folder path, for every run folder in a session folder (none if it is missing)."""
    try:
        entries = sorted(os.listdir(folder))
    except FileNotFoundError:
        return {}
    runs = {}
    for entry in entries:
        number = run_number(entry)
        if number is not None and os.path.isdir(os.path.join(folder, entry)):
            runs[number] = os.path.join(folder, entry)
    return runs
