"""MCAP recordings: writer, reader and validator (see docs/format-mcap.md).

The implementation lives in small modules: :mod:`formats.ros2_layouts`
(message types and their fixed CDR layouts), :mod:`formats.mcap_records`
(record encoding), :mod:`formats.mcap_seq` (64-bit seq over the 32-bit MCAP
sequence), :mod:`formats.mcap_writer`, :mod:`formats.mcap_scan`,
:mod:`formats.mcap_reader` and :mod:`formats.mcap_validate`.
"""

from __future__ import annotations

from .mcap_reader import McapReader
from .mcap_seq import META_SEQ_BASE
from .mcap_validate import validate
from .mcap_writer import META_CLOCK, META_FOOTER, META_HEADER, McapWriter

__all__ = ["McapWriter", "McapReader", "validate", "META_HEADER", "META_CLOCK", "META_FOOTER", "META_SEQ_BASE"]
