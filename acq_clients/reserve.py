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


def reserve_bytes(data_dir: str) -> int:
    """The reserve a run of a client with data in ``data_dir`` (which must exist) holds."""
    fs = os.statvfs(data_dir)
    return min(MAX_BYTES, fs.f_blocks * fs.f_frsize // FRACTION)


def room_for_a_run(data_dir: str, client_id: str) -> tuple[int, int]:
    """(bytes free for a new run, bytes it needs at least) on the disk of ``data_dir``.

    A run needs its reserve and as much again for its first samples; a reserve a killed
    client left is counted as free (the next run reuses it)."""
    fs = os.statvfs(data_dir)
    free = fs.f_bavail * fs.f_frsize
    try:
        free += os.path.getsize(reserve_path(data_dir, client_id))
    except OSError:
        pass
    return free, 2 * reserve_bytes(data_dir)


def reserve_path(data_dir: str, client_id: str) -> str:
    return os.path.join(data_dir, f".{client_id}.reserve")


class DiskReserve:
    """A file of ``min(MAX_BYTES, filesystem size / FRACTION)`` bytes, freed by :meth:`release`."""

    def __init__(self, data_dir: str, client_id: str) -> None:
        self.path = reserve_path(data_dir, client_id)
        self.nbytes = 0
        try:
            want = reserve_bytes(data_dir)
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


def size_text(n: int) -> str:
    """``812 bytes``, ``180 KiB``, ``4096 MiB``."""
    return f"{n} bytes" if n < 10_240 else f"{n / 1024:.0f} KiB" if n < 10 << 20 else f"{n / (1 << 20):.0f} MiB"
