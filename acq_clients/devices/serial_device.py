"""What drivers of command/response serial devices share (CyberGlove, Liberty).

The link is opened by pyserial URL; reads take the port's whole backlog at
once, so records that waited together are stamped together and then spread
back one device period apart; a streaming device that says nothing for
``silence_timeout`` is taken for gone (a Bluetooth port may stay open while
the glove is off), so the base class reconnects it. That silence is the time the
driver spent listening: a reading thread the host did not run heard nothing, but
that says nothing of the device.
"""

from __future__ import annotations

import select
import time
from typing import Any, ClassVar

import serial

from acq_common.errors import DeviceDisconnected
from acq_common.transports import SERIAL, Transport
from formats.frames import Frame

from .base import Device, DeviceState
from .ports import fd_alive, plain_fd, read_waiting

READ_MAX = 1 << 20  # bytes taken from the port per read at most


class SerialDevice(Device[Frame]):
    """A :class:`Device` on a serial link; subclasses implement ``_read_frames`` instead of ``_read_internal``."""

    transport: ClassVar[Transport] = SERIAL

    def __init__(self, *, port: str = "", silence_timeout: float = 2.0, **kwargs: Any) -> None:
        super().__init__(port=port, **kwargs)
        self.port_url = port
        self.silence_timeout = silence_timeout
        self._ser: serial.SerialBase | None = None
        self._quiet_s = 0.0  # time spent listening without a byte since the last one
        self._next_poll = 0.0  # poll mode: when the next request is due (time.monotonic())
        self._fd_of: tuple[serial.SerialBase | None, int | None] = (None, None)  # (port, plain_fd of it)

    # -- link -----------------------------------------------------------------
    def _link_alive(self) -> bool:
        return self._ser is not None and fd_alive(plain_fd(self._ser))

    @property
    def _port(self) -> serial.SerialBase:
        """The open port (DeviceDisconnected when it is closed)."""
        if self._ser is None:
            raise DeviceDisconnected(f"{self.device}: port is closed")
        return self._ser

    def _write(self, data: bytes) -> None:
        try:
            self._port.write(data)
        except (serial.SerialException, OSError) as exc:
            raise DeviceDisconnected(f"{self.device}: write failed: {exc}") from exc

    def _read_some(self, wait: float | None = None) -> bytes:
        """The port's whole backlog (so records that waited together are stamped together),
        waiting up to ``wait`` seconds (default: the port's timeout) for the first byte."""
        ser = self._port
        asked = (ser.timeout or 0.0) if wait is None else wait
        began = time.monotonic()
        try:
            port, fd = self._fd_of
            if port is not ser:  # (a port is closed only by _close, which drops it)
                fd = plain_fd(ser)
                self._fd_of = (ser, fd)
            if fd is not None:
                ready = select.select([fd], [], [], asked)[0]
                data = read_waiting(fd, READ_MAX) if ready else b""
            else:
                asked = ser.timeout or 0.0
                data = ser.read(ser.in_waiting or 1)
                while len(data) < READ_MAX and (more := ser.in_waiting):
                    data += ser.read(more)
        except (serial.SerialException, OSError) as exc:
            raise DeviceDisconnected(f"{self.device}: port {self.port_url} went away: {exc}") from exc
        if data:
            self._heard()
        else:
            # What it listened for, at most: a wait that came back late was the host not running
            # this thread (a busy machine), and what the device sent meanwhile is in the port.
            self._quiet_s += min(time.monotonic() - began, asked)
        return data

    def _discard_input(self) -> None:
        """Drop whatever waits in the port's input (bytes from before a command that starts anew)."""
        try:
            self._port.reset_input_buffer()
        except (serial.SerialException, OSError) as exc:
            raise DeviceDisconnected(f"{self.device}: port {self.port_url} went away: {exc}") from exc

    def _heard(self) -> None:
        """The device spoke (or was just started): its silence counts from now."""
        self._quiet_s = 0.0

    def _poll_due(self, timeout: float, request: bytes, default_hz: float) -> bool:
        """Poll mode: wait (``timeout`` at most) until the next poll is due, then send ``request``.

        Polls keep an absolute schedule at ``rate_hz`` (``default_hz`` if unset);
        after a stall of over a second it starts again from now, without a burst.
        """
        wait = self._next_poll - time.monotonic()
        if wait > timeout:
            self._pause(timeout)
            return False
        if wait > 0:
            self._pause(wait)
        self._next_poll += 1.0 / (self.rate_hz or default_hz)
        if time.monotonic() - self._next_poll > 1.0:
            self._next_poll = time.monotonic()
        self._write(request)
        return True

    def _pause(self, seconds: float) -> None:
        """Wait between polls: a polled device is silent then, and that counts as its silence
        as a wait for it would (not the part of it the host did not run this thread)."""
        began = time.monotonic()
        time.sleep(seconds)
        self._quiet_s += min(time.monotonic() - began, seconds)

    def _drain(self, quiet_s: float = 0.05) -> None:
        """Discard input until the line has been quiet for ``quiet_s`` (2 s at most)."""
        end = time.monotonic() + 2.0
        last = time.monotonic()
        while time.monotonic() - last < quiet_s and time.monotonic() < end:
            if self._read_some():
                last = time.monotonic()

    def _close(self) -> None:
        ser, self._ser = self._ser, None
        self._fd_of = (None, None)
        if ser is not None:
            try:
                ser.close()
            except (serial.SerialException, OSError):
                pass

    # -- reading --------------------------------------------------------------
    def _read_internal(self, timeout: float) -> list[Frame]:
        frames = self._read_frames(timeout)
        if not frames and self.state == DeviceState.STREAMING:
            quiet = self._quiet_s
            if quiet > max(self.silence_timeout, 5.0 / (self.rate_hz or 100.0)):
                raise DeviceDisconnected(f"{self.device}: no data for {quiet:.1f} s (device off or out of range?)")
        return frames

    def _read_frames(self, timeout: float) -> list[Frame]:
        raise NotImplementedError

    def _read_stream(self, deadline: float) -> list[Frame]:
        """Streamed frames: the first bytes to arrive before ``deadline`` (monotonic), decoded.

        One wait for the whole time rather than steps of the port's timeout, so a slow
        device (or one that says nothing) does not wake the reading thread for nothing."""
        frames: list[Frame] = []
        while not frames:
            data = self._read_some(max(0.0, deadline - time.monotonic()))
            if data:
                frames = self._decode(data, self.clock())
            if time.monotonic() >= deadline:
                break
        return frames

    def _decode(self, data: bytes, read_ns: int) -> list[Frame]:
        raise NotImplementedError
