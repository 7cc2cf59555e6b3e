"""Where the models' inputs come from: window tables, recordings, run folders."""

from __future__ import annotations

import os
import sys
from collections.abc import Sequence

from acq_common.errors import IncompleteRunError, ModelError, NotEnoughDataError
from formats.regions import TACTILE_STREAM

from .grasp import WindowTable, windows_from_recording
from .softness import TRACKER_STREAM

CLOCKS = ("client", "coordinator")


def load_recording(path: str, *, strict: bool = True, allow_incomplete: bool = False):
    """``importers.load``; non-strict loading keeps every intact sample and
    prints what was skipped to stderr.

    A recording that does not hold its whole run (gaps, drops, outages, a close
    that was not clean, or the coordinator's verdict ``incomplete`` in the
    session's manifest) is refused with :class:`IncompleteRunError`, unless
    ``allow_incomplete``: then its problems go to stderr and it is used. A
    non-strict read accepts a cut file's missing footer (that is what it is for).
    """
    import importers

    rec = importers.load(path, strict=strict)
    for problem in rec.problems:
        print(f"{rec.path}: {problem}", file=sys.stderr)
    found = importers.issues(rec) + _manifest_verdict(rec.path)
    found = [i for i in found if not i.startswith("damaged: ")]  # (listed above; strict decides about them)
    # a non-strict read was asked for a cut file: its missing footer is known and accepted
    refuse = [i for i in found if strict or not i.startswith("no footer")]
    if refuse and not allow_incomplete:
        raise IncompleteRunError(f"{rec.path} is incomplete: {'; '.join(refuse)} "
                                 "(use --allow-incomplete to use it anyway)")
    for issue in found:
        print(f"{rec.path}: incomplete: {issue}", file=sys.stderr)
    return rec


def _manifest_verdict(path: str) -> list[str]:
    """The coordinator's reasons when ``<session>/session.json`` says this client's run is incomplete."""
    import json

    from acq_common.folders import MANIFEST, run_number

    run_dir = os.path.dirname(os.path.abspath(path))
    number = run_number(os.path.basename(run_dir))
    manifest = os.path.join(os.path.dirname(run_dir), MANIFEST)
    if number is None or not os.path.isfile(manifest):
        return []
    try:
        with open(manifest, encoding="utf-8") as f:
            runs = json.load(f).get("runs", [])
    except (OSError, ValueError):
        return []
    client = os.path.splitext(os.path.basename(path))[0]
    for run in runs:
        cov = (run.get("clients", {}).get(client) or {}).get("coverage") if run.get("number") == number else None
        if cov and cov.get("verdict") == "incomplete":
            streams = [f"{n}: {', '.join(v['reasons'])}" for n, v in (cov.get("streams") or {}).items() if v.get("reasons")]
            return [f"the coordinator judged it incomplete ({'; '.join(cov.get('reasons', []) + streams)})"]
    return []


def windows_of(path: str, *, strict: bool = True, allow_incomplete: bool = False, **options) -> WindowTable:
    """A ``.csv`` window table as it is, or the windows of a recording file."""
    if os.fspath(path).lower().endswith(".csv"):
        return WindowTable.from_csv(path)
    return windows_from_recording(load_recording(path, strict=strict, allow_incomplete=allow_incomplete), **options)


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


def _pair(files: Sequence[str], where: str, clock: str, strict: bool, allow_incomplete: bool):
    tactile, tracker = [], []
    for path in files:
        rec = load_recording(path, strict=strict, allow_incomplete=allow_incomplete)
        if TACTILE_STREAM in rec.streams and len(rec.streams[TACTILE_STREAM]):
            tactile.append(rec)
        elif TRACKER_STREAM in rec.streams and len(rec.streams[TRACKER_STREAM]):
            tracker.append(rec)
    for found, what in ((tactile, TACTILE_STREAM), (tracker, TRACKER_STREAM)):
        if len(found) != 1:
            names = ", ".join(r.path for r in found) or "none"
            raise ModelError(f"{where}: need exactly one recording with {what}, found {len(found)} ({names})")
    return _on_clock(tactile[0], clock), _on_clock(tracker[0], clock)


def softness_inputs(paths: Sequence[str], *, clock: str = "client", strict: bool = True,
                    allow_incomplete: bool = False) -> list[tuple]:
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
            runs.append(_pair(_run_files(p), p, clock, strict, allow_incomplete))
    if files:
        runs.append(_pair(files, " + ".join(files), clock, strict, allow_incomplete))
    if not runs:
        raise NotEnoughDataError("no run folder or recording files given")
    return runs
