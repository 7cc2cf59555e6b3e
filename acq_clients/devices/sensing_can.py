"""Instrumented sensing can (Shadow Robot, HANDLE): 40 taxels and 10 accelerometers over Bluetooth serial.

The can has no public protocol; the project's framing (``docs/framings.md``)
is used: sync ``A5 43``, no element count, an 80-byte data payload per
sample, CRC-16/CCITT-FALSE. Payload of one sample:

- bytes 0..39: taxels, panel-major (panel 0 elements 0..3, panel 1 ...), uint8;
- bytes 40..79: per panel one uint32 little-endian holding the 10-bit
  accelerometer axes, x in bits 0-9, y in bits 10-19, z in bits 20-29;
  bits 30-31 are zero.

Commands (ASCII lines): ``ID``, ``START``, ``STOP``, ``RATE <hz>`` (1..100).
"""

from __future__ import annotations

from typing import Any

import numpy as np

from acq_common.errors import DeviceOpenError
from acq_wire.framing import Packet
from acq_wire.sensing_can import (
    MAX_RATE_HZ,
    MIN_RATE_HZ,
    SENSING_CAN_FORMAT,
    unpack_samples,
)
from formats.catalog import SENSING_CAN_ACCEL, SENSING_CAN_TAXELS
from formats.frames import Frame

from .framed import FramedSerialDevice


class SensingCan(FramedSerialDevice):
    """Driver of the sensing can over its Bluetooth serial port (a pyserial URL).

    Records ``sensing_can/taxels`` and ``sensing_can/accel`` (same ``seq`` and
    ``t_ns`` per sample) at ``rate_hz`` (default 100). ``stats.dropped``
    counts lost samples (each would have carried both streams).
    """

    device = "sensing_can"
    seq_source = "device"  # the frame counter of the framing
    identity_keys = ("device", "model", "serial", "firmware", "panels", "elements")
    fmt = SENSING_CAN_FORMAT
    default_baudrate = 115200

    def __init__(self, *, port: str = "", **options: Any) -> None:
        super().__init__(port=port, **options)
        if not MIN_RATE_HZ <= self.rate_hz <= MAX_RATE_HZ:
            raise DeviceOpenError(f"sensing_can: rate {self.rate_hz} Hz outside {MIN_RATE_HZ:g}..{MAX_RATE_HZ:g} Hz")

    def _configure(self) -> None:
        self.command(f"RATE {self.rate_hz:g}")
        self.info["rate_hz"] = f"{self.rate_hz:g}"
        self.period_ns = int(1e9 / self.rate_hz)

    def _decode(self, packets: list[Packet], now: int) -> list[Frame]:
        taxels, accel, ok = unpack_samples(b"".join([p.payload for p in packets]))
        self.bad_samples(int(np.count_nonzero(~ok)), "sample with reserved accelerometer bits set")
        frames: list[Frame] = []
        good = np.flatnonzero(ok).tolist()
        keep, seqs, stamps = self.packet_stamps([packets[i] for i in good], now)
        for i, seq, t in zip([good[k] for k in keep], seqs, stamps):
            frames.append(self.frame(SENSING_CAN_TAXELS.name, t, seq, taxels[i], now))
            frames.append(Frame(SENSING_CAN_ACCEL.name, t, seq, accel[i], now))  # a lost sample is one drop, not two
        return frames
