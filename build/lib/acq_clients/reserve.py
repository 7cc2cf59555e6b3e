"""Disk space held back while a run records, so a full disk still gets whole files.

When the disk fills, the write that failed has nowhere to put the footer and the MCAP
summary either: the files would end cut, readable only leniently. A client therefore
keeps a small reserve file beside its data (``<data>/.<client>.reserve``) while it
records and deletes it at the first write error, which frees the room the closing
records need. A reserve left by a killed client is reused by the next run.
"""

from __future__ import annotations

import os

MAX_BYTES = 1 << 20  # room for the footers and the summary of a long run
FRACTION = 16  # never more than this share of a small filesystem


def reserve_path(data_dir: str, client_id: str) -> str:
    return os.path.join(data_dir, f".{client_id}.reserve")


class DiskReserve:
    """A file of ``min(MAX_BYTES, filesystem size / FRACTION)`` bytes, freed by :meth:`release`."""

    def __init__(self, data_dir: str, client_id: str) -> None:
        self.path = reserve_path(data_dir, client_id)
        self.nbytes = 0
        try:
            fs = os.statvfs(data_dir)
            want = min(MAX_BYTES, fs.f_blocks * fs.f_frsize // FRACTION)
            fd = os.open(self.path, os.O_WRONLY | os.O_CREAT, 0o600)
            try:
                os.posix_fallocate(fd, 0, want)
            finally:
                os.close(fd)
            self.nbytes = want
        except OSError:
            self.release()  # no room even for this: the run records without a reserve

    def release(self) -> int:
        """Delete the reserve; returns the bytes it held (0 if there was none)."""
        held, self.nbytes = self.nbytes, 0
        try:
            os.remove(self.path)
        except FileNotFoundError:
            pass
        except OSError:
            return 0
        return held
