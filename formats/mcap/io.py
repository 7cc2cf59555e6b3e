"""MCAP recordings: writer, reader and validator (see docs/format-mcap.md).

The implementation lives in small modules: :mod:`formats.mcap.ros2_messages`
(message types and their fixed CDR layouts), :mod:`formats.mcap.records`
(record encoding), :mod:`formats.mcap.messages` (record names and
message layouts), :mod:`formats.mcap.seq` (64-bit seq over the 32-bit MCAP
sequence), :mod:`formats.mcap.writer`, :mod:`formats.mcap.scan`,
:mod:`formats.mcap.reader` and :mod:`formats.mcap.validate`.
"""

from __future__ import annotations

from .messages import META_CLOCK, META_FOOTER, META_HEADER
from .reader import McapReader
from .seq import META_SEQ_BASE
from .validate import validate
from .writer import McapWriter

__all__ = ["McapWriter", "McapReader", "validate", "META_HEADER", "META_CLOCK", "META_FOOTER", "META_SEQ_BASE"]
