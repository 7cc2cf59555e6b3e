"""Where the models' inputs come from: window tables, recordings, run folders."""

from __future__ import annotations

import os
import sys
from collections.abc import Sequence

from acq_common.errors import ModelError, NotEnoughDataError
from .grasp import WindowTable, windows_from_recording
from formats.regions import TACTILE_STREAM
from .softness import TRACKER_STREAM

CLOCKS = ("client", "coordinator")


def load_recording(path: str, *, strict: bool = True):
    """``importers.load``; non-strict loading keeps every intact sample and
    prints what was skipped to stderr."""
    import importers

    rec = importers.load(path, strict=strict)
    for problem in rec.problems:
        print(f"{rec.path}: {problem}", file=sys.stderr)
    return rec


def windows_of(path: str, *, strict: bool = True, **options) -> WindowTable:
    """A ``.csv`` window table as it is, or the windows of a recording file."""
    if os.fspath(path).lower().endswith(".csv"):
        return WindowTable.from_csv(path)
    return windows_from_recording(load_recording(path, strict=strict), **options)


def _on_clock(recording, clock: str):
    if clock not in CLOCKS:
        raise ModelError(f"clock must be one of {', '.join(CLOCKS)}, not {clock!r}")
    if clock == "client":
        return recording
    from importers.align import align_recording

    return align_recording(recording)


def _run_files(run_dir: str) -> list[str]:
    from importers.session import pick_files

    chosen, _ = pick_files(run_dir)
    if not chosen:
        raise NotEnoughDataError(f"{run_dir}: no .xml or .mcap recordings in this run folder")
    return list(chosen.values())


def _pair(files: Sequence[str], where: str, clock: str, strict: bool):
    tactile, tracker = [], []
    for path in files:
        rec = load_recording(path, strict=strict)
        if TACTILE_STREAM in rec.streams and len(rec.streams[TACTILE_STREAM]):
            tactile.append(rec)
        elif TRACKER_STREAM in rec.streams and len(rec.streams[TRACKER_STREAM]):
            tracker.append(rec)
    for found, what in ((tactile, TACTILE_STREAM), (tracker, TRACKER_STREAM)):
        if len(found) != 1:
            names = ", ".join(r.path for r in found) or "none"
            raise ModelError(f"{where}: need exactly one recording with {what}, found {len(found)} ({names})")
    return _on_clock(tactile[0], clock), _on_clock(tracker[0], clock)


def softness_inputs(paths: Sequence[str], *, clock: str = "client", strict: bool = True) -> list[tuple]:
    """(tactile recording, tracker recording) pairs.

    Every folder in ``paths`` is a run folder (``<client>.xml|mcap``, MCAP
    preferred when a client has both); the files given directly form one
    more run together. ``clock="coordinator"`` maps both onto the
    coordinator timebase with their clock records first. ``strict=False``
    keeps the intact samples of damaged files (see :func:`load_recording`).
    """
    runs = []
    files = [p for p in paths if not os.path.isdir(p)]
    for p in paths:
        if os.path.isdir(p):
            runs.append(_pair(_run_files(p), p, clock, strict))
    if files:
        runs.append(_pair(files, " + ".join(files), clock, strict))
    if not runs:
        raise NotEnoughDataError("no run folder or recording files given")
    return runs
