"""Load recordings and sessions into numpy arrays and DataFrames.

- :func:`load` reads one XML or MCAP file (recognised by content) into a
  :class:`formats.Recording`;
- :func:`load_session` reads a session folder
  (``<session>/run-<NNN>/<client>.{xml,mcap}``) into a :class:`Session`;
- :func:`load_sessions` loads several sessions (or a study folder) with every
  core, or on a Dask cluster; :func:`importers.batch.convert_many` converts a
  whole dataset the same way;
- :func:`align_recording` maps a recording onto the coordinator timebase
  (robust offset + drift fit of its clock records, see ``importers.align``).
"""

from __future__ import annotations

from .align import AlignmentError, OffsetFit, align_all, align_recording, fit_clock
from .batch import load_sessions
from .coverage import gaps, issues
from .loading import load
from .session import Run, Session, load_session

__all__ = [
    "load", "load_session", "load_sessions", "gaps", "issues", "Session", "Run",
    "align_recording", "align_all", "fit_clock", "OffsetFit", "AlignmentError",
]
