"""Serial ports for the drivers: opened by pyserial URL (exclusively), plain ttys read directly.

A plain tty or pty is read with one ``os.read`` of what waits (a backlog in one read, to
be spread at the device's period), and its liveness told by ``poll`` without reading.
"""

from __future__ import annotations

import os
import select
from typing import Any

from acq_common.errors import DeviceOpenError


def fd_alive(fd: int | None) -> bool:
    """An idle tty/pty descriptor is alive unless it reports a hang-up or an error.

    Nothing is read: bytes waiting on an idle link stay for the driver.
    """
    if fd is None:
        return True
    p = select.poll()
    p.register(fd, select.POLLIN | select.POLLHUP | select.POLLERR)
    for _, ev in p.poll(0):
        if ev & (select.POLLHUP | select.POLLERR | select.POLLNVAL):
            return False
    return True


TTY_CHUNK = 4095  # what one read of a tty returns at most: its line discipline's 4 KB buffer, less one byte
READ_STEP = 65536  # bytes asked of one os.read
# A tty hands its backlog to the line discipline 4 KB at a time, from a kernel worker, so
# right after a full read the rest may be a moment away: waiting this long for it lets a
# backlog (the reader was stalled) be read, and stamped, as one.
TTY_HANDOVER_S = 0.002


def plain_fd(port: Any) -> int | None:
    """The descriptor of a plain serial port (a tty or pty) that can be read directly, else None.

    A plain port's waiting bytes are read with one ``os.read`` (pyserial's read
    adds a select and a loop per call). URL handlers (``loop://``,
    ``socket://``, ``spy://``, ``rfc2217://`` ...) keep pyserial's read, since
    they may log or transform what passes.
    """
    import serial

    return port.fileno() if type(port) is serial.Serial and port.is_open else None


def read_waiting(fd: int, limit: int) -> bytes:
    """Bytes waiting on ``fd`` (non-blocking; the caller knows it is readable), up to ``limit``.

    A full line-discipline buffer means more may be behind it: that much is
    waited for (``TTY_HANDOVER_S``), so that records which waited together
    (say through a stall of the reader) come back in one read, to be spread back
    at the device's period rather than stamped 4 KB at a time as they are handed
    over. Raises OSError when the port is gone (end of file on a readable port).
    """
    chunk = os.read(fd, min(limit, READ_STEP))  # (os.read allocates its whole size first)
    if not chunk:
        raise OSError("the port reports data but gives none (unplugged?)")
    chunks, size = [chunk], len(chunk)  # joined once: a backlog comes 4 KB a read
    while size < limit and len(chunk) >= TTY_CHUNK:
        if not select.select([fd], [], [], TTY_HANDOVER_S)[0]:
            break
        try:
            chunk = os.read(fd, min(limit - size, READ_STEP))
        except BlockingIOError:
            break
        if not chunk:
            break
        chunks.append(chunk)
        size += len(chunk)
    return chunks[0] if len(chunks) == 1 else b"".join(chunks)


def open_serial(url: str, *, baudrate: int = 115200, timeout: float = 0.05, device: str = "device"):
    """Open a serial port by pyserial URL, with a clear error if it cannot be opened.

    A local port is opened exclusively (pyserial's ``exclusive``: an advisory lock
    every driver takes), so two drivers never share one: a driver still trying to
    reopen a port that went away (a pty whose number the system has given to
    another device since, say) fails to open it while another driver has it,
    instead of taking half its bytes and sending it commands
    (docs/results/bench_loaded_lab.md).
    """
    import serial

    if not url:
        raise DeviceOpenError(f"{device}: no port given (use --port URL, e.g. /dev/ttyUSB0 or socket://host:port)")
    try:
        return serial.serial_for_url(url, baudrate=baudrate, timeout=timeout, write_timeout=1.0, exclusive=True)
    except (serial.SerialException, OSError, ValueError) as exc:
        raise DeviceOpenError(f"{device}: cannot open port {url}: {exc}") from exc
