"""Load recordings and sessions into numpy arrays and DataFrames.

- :func:`load` reads one XML or MCAP file (recognised by content) into a
  :class:`formats.Recording`;
- :func:`load_session` reads a session folder
  (``<session>/run-<NNN>/<client>.{xml,mcap}``) into a :class:`Session`.
"""

from __future__ import annotations

from .loading import load
from .session import Run, Session, load_session

__all__ = ["load", "load_session", "Session", "Run"]
