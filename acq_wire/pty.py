"""Real pseudo-terminals for serial-device simulators.

The simulator holds the master side; a driver opens ``slave_path`` exactly as
it would open ``/dev/ttyUSB0``. The simulator also keeps one slave descriptor
open, so the master never sees EIO while no driver is connected (for example
while a driver reconnects).
"""

from __future__ import annotations

import os
import termios
import tty


class PtyLink:
    """A raw-mode pseudo-terminal pair. Close it to make the port disappear."""

    def __init__(self) -> None:
        self.master_fd, self._slave_fd = os.openpty()
        tty.setraw(self._slave_fd, termios.TCSANOW)
        attrs = termios.tcgetattr(self._slave_fd)
        attrs[3] &= ~termios.ECHO
        termios.tcsetattr(self._slave_fd, termios.TCSANOW, attrs)
        self.slave_path = os.ttyname(self._slave_fd)
        self._closed = False

    def close(self) -> None:
        """Close both ends: a driver on the slave then sees the port vanish."""
        if self._closed:
            return
        self._closed = True
        for fd in (self._slave_fd, self.master_fd):
            try:
                os.close(fd)
            except OSError:
                pass

    def __enter__(self) -> "PtyLink":
        return self

    def __exit__(self, *exc) -> None:
        self.close()
