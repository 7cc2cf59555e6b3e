"""A simulator's end of a serial link: a pseudo-terminal's master, or a pyserial port by URL.

A device's port never makes the device wait: what the reader does not take yet is kept
and handed over as it takes it, as a real port's buffer does.
"""

from __future__ import annotations

import os
import select
import threading
import time
from typing import TYPE_CHECKING, Protocol

from .pty import PtyLink

if TYPE_CHECKING:
    import serial

# What a pty's simulator keeps for a reader that is behind (the kernel's buffer is full): a
# device samples on time whatever the host does, and its port hands the backlog over when the
# host takes it. Beyond this much (nobody reading at all), the oldest bytes are dropped.
MAX_BACKLOG = 8 << 20


class SimulatorLink(Protocol):
    """What a simulator needs of its end of a link: a :class:`SerialLink`, or a bridge's
    :class:`~acq_wire.tekscan_bridge.TcpServerLink`."""

    @property
    def where(self) -> str:
        """What a driver connects to."""
        ...

    def wait_readable(self, timeout: float) -> bool: ...

    def read(self) -> bytes: ...

    def write(self, data: bytes) -> None: ...

    def close(self) -> None: ...


class SerialLink:
    """A simulator's end of a link: a pty master, or a pyserial port by URL."""

    def __init__(self, *, pty: PtyLink | None = None, url: str | None = None, baudrate: int = 115200) -> None:
        if (pty is None) == (url is None):
            raise ValueError("give exactly one of pty or url")
        self.pty = pty
        self._port: serial.SerialBase | None = None
        self._backlog = bytearray()  # bytes written but not yet taken by the pty (its buffer was full)
        # Replies, records and injected faults come from more than one thread; a bytearray being
        # written out (os.write holds its buffer) cannot grow meanwhile.
        self._backlog_lock = threading.Lock()
        self.written = 0  # bytes the pty has taken so far
        self.dropped = 0  # bytes dropped from a backlog over MAX_BACKLOG
        if pty is not None:
            os.set_blocking(pty.master_fd, False)  # nobody reading must not stall the device
        if url is not None:
            import serial

            self._port = serial.serial_for_url(url, baudrate=baudrate, timeout=0)

    @classmethod
    def open(cls, url: str | None = None, *, baudrate: int = 115200) -> "SerialLink":
        """A link on a new pseudo-terminal, or on the pyserial ``url``."""
        return cls(pty=PtyLink()) if url is None else cls(url=url, baudrate=baudrate)

    @property
    def where(self) -> str:
        """What a driver connects to."""
        return self.pty.slave_path if self.pty else self._serial.portstr

    def wait_readable(self, timeout: float) -> bool:
        """Wait up to ``timeout`` for bytes from the driver; meanwhile hand over any backlog."""
        if self.pty:
            fd = self.pty.master_fd
            r, w, _ = select.select([fd], [fd] if self._backlog else [], [], max(timeout, 0))
            if w:
                self.hand_over()
            return bool(r)
        deadline = time.monotonic() + max(timeout, 0)
        while not self._serial.in_waiting:
            if time.monotonic() >= deadline:
                return False
            time.sleep(0.001)
        return True

    def read(self) -> bytes:
        if self.pty:
            try:
                return os.read(self.pty.master_fd, 4096)
            except OSError:
                return b""
        port = self._serial
        return port.read(port.in_waiting or 1)

    def write(self, data: bytes) -> None:
        """Write ``data``, never waiting: what the pty cannot take now (its reader is behind) is
        kept, in order, and handed over as it takes it (:meth:`wait_readable`), as a device's port
        does; a backlog over ``MAX_BACKLOG`` (nobody reading) loses its oldest bytes."""
        if not self.pty:
            self._serial.write(data)
            self.written += len(data)
            return
        with self._backlog_lock:
            self._backlog += data
            self._flush()
            if len(self._backlog) > MAX_BACKLOG:
                cut = len(self._backlog) - MAX_BACKLOG
                del self._backlog[:cut]
                self.dropped += cut

    def hand_over(self) -> None:
        """Give the pty what of the backlog it takes now (it was found writable)."""
        with self._backlog_lock:
            self._flush()

    @property
    def pending(self) -> int:
        """Bytes written that the pty has not taken yet."""
        return len(self._backlog)

    @property
    def _serial(self) -> serial.SerialBase:
        """The pyserial port of a link not on a pty."""
        assert self._port is not None, "a link is on a pty or on a pyserial port"
        return self._port

    def _flush(self) -> None:
        assert self.pty is not None, "only a pty's link keeps a backlog"
        fd = self.pty.master_fd
        while self._backlog:
            try:
                n = os.write(fd, self._backlog)
            except BlockingIOError:
                return
            except OSError:  # the pty is gone: nobody will take these
                self.dropped += len(self._backlog)
                self._backlog.clear()
                return
            del self._backlog[:n]
            self.written += n

    def close(self) -> None:
        if self.pty:
            self.pty.close()
        if self._port is not None:
            self._port.close()
