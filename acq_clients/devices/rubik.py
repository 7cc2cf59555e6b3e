"""Driver of the instrumented Rubik cube on a CAN bus.

The cube's messages are described in ``rubik.dbc`` (beside this module): each
face sends three 8-byte frames of four uint16 little-endian values (9 taxels,
3 accelerometer axes per face). The DBC is the single source of the layout; a
lab whose firmware differs edits (or passes ``dbc=``) a DBC, not this code.

Signal names in the DBC follow ``<stream>_<face>_<channel>``: the signal
``taxels_green_t4`` is channel ``green.t4`` of the catalog stream
``rubik/taxels``. Every channel of the cube's streams must appear exactly once.

At load time cantools reads the DBC into a table ``frame id -> message``
(byte layout, destination indices in the sample, valid range). At run time
messages whose signals are byte-aligned little-endian unsigned integers (the
cube's) are decoded with one precompiled :class:`struct.Struct`; any other
layout falls back to cantools' decoder.

A cube sample is emitted when one frame of every message has arrived. A new
cycle starts when a frame arrives for a message already received in the
current cycle, or after a silence longer than ``cycle_gap_s`` (half the
nominal period by default), so the frames of two cycles are never mixed. An
abandoned partial cycle is an *incomplete sample*: it takes a sequence number,
so it shows as a gap in ``seq`` and the base class counts it in
``stats.dropped`` (one per lost cube sample); :attr:`RubikCube.incomplete`
counts the same. Frames with an unknown id, a wrong length, values out of the
DBC's range, error and remote frames are counted in ``stats.parse_errors``.
"""

from __future__ import annotations

import time
from collections.abc import Callable
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np

from acq_common.errors import DeviceDisconnected, DeviceOpenError
from acq_common.transports import CAN
from acq_wire.rubik import (
    DEFAULT_BITRATE,
    DEVICE,
    CubeAssembler,
    load_layout,
    resolve_bus_config,
)
from formats.frames import Frame

from .base import Device, DeviceState

if TYPE_CHECKING:
    import can

_MAX_FRAMES_PER_READ = 4096


class RubikCube(Device[Frame]):
    """The instrumented Rubik cube on a python-can bus.

    ``interface``/``channel`` select any python-can interface (``socketcan``
    and ``can0`` on a lab machine, ``virtual`` in tests); ``bitrate`` is passed
    to interfaces that set it (SocketCAN's is set with ``ip link``); other
    keyword arguments go to :class:`can.Bus`. ``dbc`` replaces the packaged
    DBC. ``cycle_gap_s`` (default: half the nominal period) is the silence that
    ends a cycle. ``t_ns`` of a sample is the arrival time of the frame that
    completed it (the bus's receive timestamp when it is on this clock), minus
    ``latency_ns``.
    """

    device = DEVICE
    transport = CAN

    def __init__(
        self,
        *,
        interface: str | None = "socketcan",
        channel: Any = "can0",
        bitrate: int = DEFAULT_BITRATE,
        dbc: str | Path | None = None,
        cycle_gap_s: float | None = None,
        rate_hz: float | None = None,
        latency_ns: int = 0,
        clock: Callable[[], int] = time.time_ns,
        **bus_kwargs: Any,
    ) -> None:
        if "port" in bus_kwargs:
            raise DeviceOpenError("rubik: the cube is on a CAN bus: give interface= and channel= "
                                  "(--can-interface/--can-channel), not a serial port")
        super().__init__(rate_hz=rate_hz, latency_ns=latency_ns, clock=clock, interface=interface,
                         channel=channel, bitrate=bitrate, dbc=str(dbc) if dbc else None, **bus_kwargs)
        self.bus_config = resolve_bus_config(interface, channel, bitrate=bitrate, **bus_kwargs)
        self.layout = load_layout(str(dbc) if dbc else None)
        nominal = rate_hz or self.layout.specs[0].rate_hz
        self.assembler = CubeAssembler(
            self.layout,
            cycle_gap_s=0.5 / nominal if cycle_gap_s is None else (cycle_gap_s or None),
            on_error=self._on_parse_error,
            on_incomplete=self._on_incomplete,
        )
        self._bus: can.BusABC | None = None

    @property
    def where(self) -> str:
        return f"{self.bus_config.get('interface')}:{self.bus_config.get('channel')}"

    @property
    def incomplete(self) -> int:
        """Cube samples abandoned because a frame was missing or malformed."""
        return self.assembler.incomplete

    # -- Device ------------------------------------------------------------
    def _open(self) -> None:
        import can

        try:
            self._bus = can.Bus(**self.bus_config)
        except (can.CanError, OSError, ValueError, ImportError) as exc:
            raise DeviceOpenError(
                f"rubik: cannot open CAN bus {self.where}: {exc} "
                "(on Linux: ip link set can0 up type can bitrate 1000000)"
            ) from exc
        self.info = {"bus": self.where, "dbc": self.layout.source, "messages": str(len(self.layout.messages))}

    def _start(self) -> None:
        self._flush()
        # after a reconnection seq goes on (never backwards within a recording)
        self.assembler.reset(keep_seq=self.state == DeviceState.LOST)

    def _stop(self) -> None:
        pass  # the cube streams continuously; frames queued while stopped are flushed at start

    def _close(self) -> None:
        bus, self._bus = self._bus, None
        if bus is not None:
            bus.shutdown()

    def _read_internal(self, timeout: float) -> list[Frame]:
        frames: list[Frame] = []
        deadline = time.monotonic() + timeout
        wait = timeout
        for _ in range(_MAX_FRAMES_PER_READ):
            msg = self._recv(wait)
            if msg is None:
                break
            done = self.assembler.feed(
                msg.arbitration_id, msg.data, msg.timestamp, is_extended=msg.is_extended_id,
                is_error=msg.is_error_frame, is_remote=msg.is_remote_frame,
            )
            if done is not None:
                frames += self._frames(msg.timestamp, *done)
            remaining = deadline - time.monotonic()
            if frames or remaining <= 0:
                wait = 0.0  # return what is ready, after draining what is already queued
            else:
                wait = remaining
        return frames

    # -- helpers -------------------------------------------------------------
    def _recv(self, wait: float):
        import can

        if self._bus is None:
            raise DeviceDisconnected(f"rubik: CAN bus {self.where} is closed")
        try:
            return self._bus.recv(wait)
        except (can.CanError, OSError) as exc:
            raise DeviceDisconnected(f"rubik: CAN bus {self.where} went down: {exc}") from exc

    def _flush(self) -> None:
        for _ in range(100_000):
            if self._recv(0.0) is None:
                return

    def _frames(self, arrived_s: float, seq: int, sample: np.ndarray) -> list[Frame]:
        read_ns = self.clock()
        t_ns = self._arrival_ns(arrived_s, read_ns) - self.latency_ns
        self.count_seq(self.streams[0], seq)  # once per cube sample: a lost sample is one drop
        return [Frame(name, t_ns, seq, values, read_ns) for name, values in self.layout.split(sample).items()]

    def _arrival_ns(self, arrived_s: float, now: int) -> int:
        """Arrival time on ``self.clock``: read time ``now`` minus the frame's age when
        the bus timestamp is on the system clock (SocketCAN, virtual)."""
        age = time.time_ns() - int(arrived_s * 1e9)
        if not -1_000_000 <= age <= 10_000_000_000:  # interface stamps on another clock
            age = 0
        return now - max(age, 0)

    def _on_parse_error(self, reason: str) -> None:
        self.stats.parse_errors += 1
        self.stats.last_error = reason

    def _on_incomplete(self, reason: str) -> None:
        self.stats.last_error = reason
