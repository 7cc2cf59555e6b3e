"""Byte buffers of parsers whose records end with a separator (the glove's NUL, the Liberty's newline)."""

from __future__ import annotations


class Delimited:
    """The buffer of a parser whose records end with ``sep``: bytes in, whole pieces out.

    A tail longer than ``limit`` without ``sep`` is garbage: it is dropped and
    :meth:`feed` says so (the parser counts it as an error).
    """

    def __init__(self, sep: bytes, limit: int) -> None:
        self.sep = sep
        self.limit = limit
        self.tail = b""

    def reset(self) -> None:
        self.tail = b""

    def feed(self, data: bytes) -> tuple[list[bytes], bool]:
        """The pieces ``data`` completes, and whether an over-long tail was dropped."""
        pieces = (self.tail + data).split(self.sep)
        self.tail = pieces.pop()
        if len(self.tail) > self.limit:
            self.tail = b""
            return pieces, True
        return pieces, False
