"""CRC-32 of large buffers (zlib's polynomial, the one MCAP and the XML checksums use).

ISA-L's implementation (the ``isal`` package) when it is installed: several times
faster than zlib's on large buffers and it releases the GIL, so the MCAP reader's
checks overlap with decoding; zlib's otherwise. Both give the same values.
"""

from __future__ import annotations

try:
    from isal.isal_zlib import crc32
except ImportError:  # pragma: no cover - isal is a dependency; zlib is the same function, slower
    from zlib import crc32

__all__ = ["crc32"]
