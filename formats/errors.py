"""The project's exception tree. Every error raised on purpose derives from
:class:`HandleError`, so a caller can catch the whole family with one clause.

Other packages add their own branches (devices, protocol) under this root.
"""

from __future__ import annotations


class HandleError(Exception):
    """Root of every handle-acq error."""


class UnknownStreamError(HandleError, KeyError):
    """A device or stream name that the catalog does not know."""

    def __str__(self) -> str:  # KeyError would quote the message
        return str(self.args[0]) if self.args else ""


class FormatError(HandleError):
    """A recording file that cannot be read or written as asked."""


class UnknownFormatError(FormatError):
    """The file's format could not be recognised from content or suffix."""


class CorruptRecordingError(FormatError):
    """A recording with damaged content.

    ``path`` names the file and ``position`` says where (a byte offset, or a
    line number for XML, as ``where`` describes).
    """

    def __init__(self, message: str, *, path: str = "", position: int | None = None, where: str = "byte") -> None:
        self.path = str(path)
        self.position = position
        self.where = where
        loc = f" at {where} {position}" if position is not None else ""
        super().__init__(f"{self.path}{loc}: {message}" if self.path else message)


class TruncatedRecordingError(CorruptRecordingError):
    """A recording that ends before its footer/summary (for example after a crash)."""
