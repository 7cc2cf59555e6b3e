"""Driver side of the project's framing (Tekscan bridge, sensing can): a framed port and the driver base class.

The codec itself (:class:`acq_wire.framing.FrameDecoder`, :class:`~acq_wire.framing.FrameFormat`)
is shared with the device side in :mod:`acq_wire.framing`.
"""

from __future__ import annotations

import select
import time
from typing import Any, ClassVar

from acq_clients.devices.base import Device
from acq_clients.devices.devclock import COUNTER_SLACK_NS
from acq_clients.devices.ports import fd_alive, open_serial, plain_fd, read_waiting
from acq_common.errors import (
    DeviceDisconnected,
    DeviceError,
    DeviceOpenError,
    DeviceReplyError,
    DeviceTimeout,
)
from acq_common.transports import SERIAL, Transport
from acq_wire.framing import (
    KIND_DATA,
    KIND_ERROR,
    QUIET_S,
    READ_CHUNK,
    FrameDecoder,
    FrameFormat,
    Packet,
    SeqUnwrapper,
    parse_fields,
    split_command,
)
from formats.catalog import DEFAULT_STREAMS, stream
from formats.frames import Frame


class FramedPort:
    """Driver side of a framed link: send commands, collect replies and data.

    ``port`` is an open pyserial port with read timeout 0; waiting is done
    with ``select`` on its descriptor, so a read returns as soon as bytes
    arrive and takes all of them (also for ``socket://``). Data packets that
    arrive while waiting for a reply are kept and handed out by the next
    :meth:`read`.
    """

    def __init__(self, port, fmt: FrameFormat, device: str, *, decoder: FrameDecoder | None = None) -> None:
        self.port = port
        self.device = device
        self.decoder = decoder or FrameDecoder(fmt)
        self._pending: list[Packet] = []
        self._got_bytes = False
        try:
            self._fd: int | None = port.fileno()
        except (AttributeError, OSError, ValueError):
            self._fd = None

    def command(self, line: str, *, timeout: float = 1.0, keep_data: bool = True) -> str:
        """Send one command; return the reply text after the verb.

        Raises DeviceReplyError for an ``E`` reply, DeviceTimeout if none comes.
        """
        if not line.isascii() or "\n" in line or "\r" in line:
            raise DeviceError(f"{self.device}: a command is one line of ASCII, not {line!r}")
        verb = split_command(line)[0]
        self._write((line + "\n").encode("ascii"))
        deadline = time.monotonic() + timeout
        reply: Packet | None = None
        quiet_since = time.monotonic()
        while reply is None and time.monotonic() < deadline:
            packets = self._receive(min(deadline - time.monotonic(), QUIET_S))
            if self._got_bytes:
                quiet_since = time.monotonic()
            elif self.decoder.pending and time.monotonic() - quiet_since >= QUIET_S:
                packets = self.decoder.abandon()  # a truncated frame must not hide the reply behind it
                quiet_since = time.monotonic()
            for p in packets:
                if p.kind == KIND_DATA:
                    if keep_data:
                        self._pending.append(p)
                elif reply is None and p.text.partition(" ")[0] == verb:
                    reply = p  # (a reply with another verb is late, for an earlier command)
        if reply is not None:
            rest = reply.text.partition(" ")[2]
            if reply.kind == KIND_ERROR:
                raise DeviceReplyError(f"{self.device}: command {line!r} refused: {rest}")
            return rest
        raise DeviceTimeout(f"{self.device}: no reply to {line!r} within {timeout:g} s")

    def read(self, timeout: float) -> list[Packet]:
        """Data packets that arrived within ``timeout`` (replies are dropped)."""
        if self._pending:
            out, self._pending = self._pending, []
            return out + [p for p in self._receive(0.0) if p.kind == KIND_DATA]
        deadline = time.monotonic() + timeout
        while True:
            out = [p for p in self._receive(deadline - time.monotonic()) if p.kind == KIND_DATA]
            if out or time.monotonic() >= deadline:
                return out

    def discard(self) -> None:
        """Drop everything received so far (e.g. after a stop)."""
        self._pending.clear()
        try:
            self.port.reset_input_buffer()
        except OSError as exc:
            raise DeviceDisconnected(f"{self.device}: port gone: {exc}") from exc
        self.decoder.reset()

    def _receive(self, timeout: float) -> list[Packet]:
        """What arrives within ``timeout`` (at least one poll), through the decoder."""
        import serial

        self._got_bytes = False
        try:
            if not self._wait(timeout):
                return []
            fd = plain_fd(self.port)
            # whatever is there (the port's timeout is 0)
            data = read_waiting(fd, READ_CHUNK) if fd is not None else self.port.read(READ_CHUNK)
        except (serial.SerialException, OSError) as exc:
            raise DeviceDisconnected(f"{self.device}: port gone: {exc}") from exc
        self._got_bytes = bool(data)
        return self.decoder.feed(data) if data else []

    def _wait(self, timeout: float) -> bool:
        if self._fd is not None:
            return bool(select.select([self._fd], [], [], max(timeout, 0.0))[0])
        deadline = time.monotonic() + timeout  # URL handlers without a descriptor (loop://): poll
        while not self.port.in_waiting:
            if time.monotonic() >= deadline:
                return False
            time.sleep(0.001)
        return True

    def _write(self, data: bytes) -> None:
        import serial

        try:
            self.port.write(data)
        except (serial.SerialException, OSError) as exc:
            raise DeviceDisconnected(f"{self.device}: port gone: {exc}") from exc

    def close(self) -> None:
        try:
            self.port.close()
        except OSError:
            pass


class FramedSerialDevice(Device[Frame]):
    """Base of the drivers on a framed serial link (Tekscan bridge, sensing can).

    ``port`` is a pyserial URL. On open the driver stops any stream, asks
    ``ID`` (filling ``info``) and applies its configuration (:meth:`_configure`);
    subclasses turn data packets into frames in :meth:`_decode`.
    """

    transport: ClassVar[Transport] = SERIAL
    fmt: ClassVar[FrameFormat]
    default_baudrate: ClassVar[int] = 115200
    rate_hz: float  # the stream's nominal rate when none is given

    def __init__(
        self, *, port: str = "", baudrate: int | None = None, reply_timeout: float = 1.0, **options: Any
    ) -> None:
        super().__init__(port=port, baudrate=baudrate or self.default_baudrate, **options)
        if self.rate_hz is None:
            self.rate_hz = stream(DEFAULT_STREAMS[self.device][0]).rate_hz
        self.port = port
        self.baudrate = baudrate or self.default_baudrate
        self.reply_timeout = reply_timeout
        self.decoder = FrameDecoder(self.fmt)
        self.bad_frames = 0  # well framed, but not a usable sample (counted in stats.rejected)
        self.period_ns = int(1e9 / self.rate_hz)
        self._link: FramedPort | None = None
        self._seq = SeqUnwrapper()

    def command(self, line: str, *, keep_data: bool = True) -> str:
        """Send one command and return the reply text (see the device's command list)."""
        if self._link is None:
            raise DeviceError(f"{self.device}: not open")
        return self._link.command(line, timeout=self.reply_timeout, keep_data=keep_data)

    def _open(self) -> None:
        port = open_serial(self.port, baudrate=self.baudrate, timeout=0, device=self.device)
        self._link = FramedPort(port, self.fmt, self.device, decoder=self.decoder)
        self.decoder.reset()
        errors = self.decoder.errors
        try:
            self.command("STOP", keep_data=False)
            self._link.discard()
            # Bytes before the STOP reply belong to a stream someone else left running
            # (maybe cut mid-frame): not errors of this session.
            self.decoder.errors = errors
            self.info = {"port": self.port, **parse_fields(self.command("ID"))}
            self._configure()
        except DeviceTimeout as exc:
            self._close()
            raise DeviceOpenError(f"{self.device}: {self.port} does not answer like a {self.device}: {exc}") from exc
        except DeviceError:
            self._close()
            raise

    def _configure(self) -> None:
        """Apply the driver's settings after ``ID`` (default: nothing)."""

    def _link_alive(self) -> bool:
        return self._link is not None and fd_alive(plain_fd(self._link.port))

    def _start(self) -> None:
        if self._link is not None:
            # Frames the device sent after the last stop's drain (or a stream someone else left
            # running) are no part of this stream: numbered as its first, they would anchor its clock.
            self._link.discard()
        self.gate.start(self.period_ns, self.clock_scale)
        self.command("START")
        self._seq.restart()

    def _stop(self) -> None:
        self.command("STOP", keep_data=False)
        if self._link is not None:
            self._link.discard()

    def _close(self) -> None:
        if self._link is not None:
            self._link.close()
            self._link = None

    def _read_internal(self, timeout: float) -> list[Frame]:
        if self._link is None:
            raise DeviceDisconnected(f"{self.device}: not connected")
        seen = self.decoder.errors
        packets = self._link.read(timeout)
        frames = self._decode(packets, self.clock()) if packets else []
        if self.decoder.errors != seen:
            self.stats.last_error = self.decoder.last_error
        self.stats.parse_errors = self.decoder.errors
        return frames

    def bad_samples(self, n: int, why: str, reason: str = "value_range") -> None:
        """Count ``n`` well-framed packets that are not usable samples (rejected for ``reason``)."""
        if n:
            self.bad_frames += n
            self.reject(reason, n, why)

    def in_sequence(self, packets: list[Packet]) -> tuple[list[int], list[int]]:
        """Which packets carry frame counters the device can have sent, and their unwrapped
        numbers: each after the last one kept (a step of 0 repeats it, one of over half the
        counter's range comes from before it), and none further on since the start than the
        device's clock can have counted (:class:`~acq_clients.devices.devclock.ArrivalGate`;
        ``COUNTER_SLACK_NS`` more for the next one). The others are rejected (``counter``)."""
        keep: list[int] = []
        seqs: list[int] = []
        # The slack is for the next frame only: frames said lost (a step over one) must fit the
        # clock itself, or a stray frame's counter could take any place in the slack's window.
        near, far = self.gate.bound(slack_ns=COUNTER_SLACK_NS), self.gate.bound()
        for i, p in enumerate(packets):
            since_start, step = self._seq.peek(p.seq)
            bound = near if step <= 1 else far
            if (step == 0 and self._seq.started) or step > self._seq.mod // 2 or since_start >= bound:
                self.reject("counter", 1, f"frame counter {p.seq} out of sequence")
                continue
            keep.append(i)
            seqs.append(self._seq(p.seq))
        return keep, seqs

    def _decode(self, packets: list[Packet], now: int) -> list[Frame]:
        """Frames of ``packets`` read at client time ``now`` (stamp them with :meth:`packet_stamps`)."""
        raise NotImplementedError

    def packet_stamps(self, packets: list[Packet], now: int) -> tuple[list[int], list[int], list[int]]:
        """The packets in sequence (their indices, :meth:`in_sequence`), their unwrapped sequence
        numbers and their instants: the frame counter is the device's clock, one count per period."""
        keep, seqs = self.in_sequence(packets)
        return keep, seqs, self.device_stamps(seqs, now, self.period_ns)
