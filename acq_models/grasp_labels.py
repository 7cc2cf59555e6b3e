"""Training windows labelled by an annotator's labels (``handle annotate``, ``handle label``).

A recording in a session's run folder is windowed on the coordinator clock
(its clock records map it there, the labels' timebase); each window that lies
wholly inside one of the annotator's interval labels of a grasp primitive
gets that label. Windows no label covers, windows a label boundary cuts, and
labels that are not grasp primitives (in-hand manipulation, instants) give no
training window; :class:`AnnotatedWindows` counts them so nothing is dropped
unseen.
"""

from __future__ import annotations

import os
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

from acq_common.errors import ModelError, NotEnoughDataError
from formats.regions import PRIMITIVES

from .grasp import WindowTable, normalise_label, windows_from_recording


@dataclass
class AnnotatedWindows:
    """The labelled windows and what was left out."""

    table: WindowTable
    annotator: str
    unlabelled: int  # windows no primitive label wholly covers
    other_labels: int  # the annotator's labels that are not grasp primitives


def session_run_of(path: str) -> tuple[str, int]:
    """``(session folder, run number)`` of a recording inside ``SESSION/run-NNN/``."""
    from acq_common.folders import run_number

    run_dir = os.path.dirname(os.path.abspath(path))
    number = run_number(os.path.basename(run_dir))
    if number is None:
        raise ModelError(f"{path}: not in a session's run folder (run-NNN), so it has no labels")
    return os.path.dirname(run_dir), number


def label_windows(table: WindowTable, labels: Sequence, window_ms: float, annotator: str) -> AnnotatedWindows:
    """Label the windows of ``table`` (coordinator-clock starts) with ``annotator``'s primitive labels."""
    mine = [x for x in labels if x.by == annotator and x.end_ns > x.start_ns]
    prims = [(x.start_ns, x.end_ns, normalise_label(x.label)) for x in mine if normalise_label(x.label) in PRIMITIVES]
    width = int(round(window_ms * 1e6))
    keep, names = [], []
    for i, t in enumerate(table.t_ns):
        hit = [name for s, e, name in prims if s <= t and t + width <= e]
        if len(set(hit)) == 1:
            keep.append(i)
            names.append(hit[0])
    idx = np.asarray(keep, dtype=np.int64)
    out = WindowTable(table.t_ns[idx], table.means[idx], names, table.source)
    return AnnotatedWindows(out, annotator, len(table) - len(idx), len(mine) - len(prims))


def annotated_windows(recording, annotator: str, **options) -> AnnotatedWindows:
    """Windows of an imported recording of a session run, labelled by ``annotator``'s labels of that run."""
    from importers.align import align_recording
    from importers.labels import read_labels

    session_dir, run = session_run_of(recording.path)
    labels = read_labels(session_dir, run)
    who = sorted({x.by for x in labels})
    if annotator not in who:
        raise NotEnoughDataError(f"{session_dir}: run {run} has no labels by {annotator!r} "
                                 f"(annotators: {', '.join(who) or 'none'})")
    table = windows_from_recording(align_recording(recording), **options)
    found = label_windows(table, labels, options.get("window_ms", 500.0), annotator)
    if not len(found.table):
        raise NotEnoughDataError(f"{recording.path}: no window lies inside a grasp-primitive label by {annotator!r}")
    return found
