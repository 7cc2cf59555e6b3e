"""Tekscan Grip tactile glove, through the Tekscan bridge's frame stream.

The vendor SDK runs in a bridge process (:mod:`.tekscan_bridge`); this driver
talks to the bridge over a pyserial URL (a serial port, a pseudo-terminal or
``socket://host:port``) using the framing in ``docs/framings.md``. It records
``tekscan/pressure`` (361 raw 8-bit elements) at up to 850 Hz, numbering
samples by the bridge's frame counter so that lost frames count as drops.
"""

from __future__ import annotations

from typing import Any

import numpy as np

from acq_common.errors import DeviceOpenError
from acq_wire.framing import Packet, parse_fields
from acq_wire.tekscan import MIN_PERIOD_US, TEKSCAN_FORMAT
from formats.catalog import TEKSCAN_PRESSURE
from formats.frames import Frame

from .framed import FramedSerialDevice

STREAM = TEKSCAN_PRESSURE.name
WIDTH = TEKSCAN_PRESSURE.width


class TekscanGrip(FramedSerialDevice):
    """Driver of the Grip glove via the bridge.

    ``rate_hz`` (default 500, max 850) becomes the bridge's frame period;
    ``sensitivity`` (1-40), ``equilibration`` and ``calibration`` (file names
    on the bridge machine) are applied on open when given. ``info`` holds the
    bridge's identity (sensor, serial, model, map, elements, period, ...).
    """

    device = "tekscan"
    seq_source = "device"  # the frame counter of the framing
    identity_keys = ("sensor", "serial", "model", "map", "elements")
    fmt = TEKSCAN_FORMAT
    default_baudrate = 3_000_000  # 850 Hz needs ~318 kB/s; ignored by ptys, USB-CDC and sockets

    def __init__(
        self,
        *,
        port: str = "",
        sensitivity: int | None = None,
        equilibration: str = "",
        calibration: str = "",
        **options: Any,
    ) -> None:
        super().__init__(
            port=port, sensitivity=sensitivity, equilibration=equilibration, calibration=calibration, **options
        )
        if not 0 < self.rate_hz <= 1e6 / MIN_PERIOD_US:
            raise DeviceOpenError(f"tekscan: rate {self.rate_hz} Hz outside 0..{TEKSCAN_PRESSURE.max_rate_hz:g} Hz")
        self.sensitivity = sensitivity
        self.equilibration = equilibration
        self.calibration = calibration

    def _configure(self) -> None:
        elements = int(self.info.get("elements", WIDTH))
        if elements != WIDTH:
            raise DeviceOpenError(f"tekscan: the bridge's sensor has {elements} elements, this driver records {WIDTH}")
        period_us = min(max(round(1e6 / self.rate_hz), MIN_PERIOD_US), 1_000_000)
        self.command(f"PERIOD {period_us}")
        if self.sensitivity is not None:
            self.command(f"SENS {int(self.sensitivity)}")
        if self.equilibration:
            self.command(f"EQU {self.equilibration}")
        if self.calibration:
            self.command(f"CAL {self.calibration}")
        self.info = {"port": self.port, **parse_fields(self.command("ID"))}
        self.period_ns = int(period_us * 1000)

    def _decode(self, packets: list[Packet], now: int) -> list[Frame]:
        good = [p for p in packets if p.count == WIDTH]
        self.bad_samples(len(packets) - len(good), f"data frame without {WIDTH} elements", "length")
        if not good:
            return []
        values = np.frombuffer(b"".join([p.payload for p in good]), dtype=np.uint8).reshape(len(good), WIDTH)
        keep, seqs, stamps = self.packet_stamps(good, now)
        return [self.frame(STREAM, t, q, values[i], now) for i, q, t in zip(keep, seqs, stamps)]
