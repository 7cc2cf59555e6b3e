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

from formats.catalog import CAN_PANELS, SENSING_CAN_ACCEL, SENSING_CAN_TAXELS
from formats.frames import Frame

from .errors import DeviceOpenError
from .framing import FramedSerialDevice, FrameFormat, Packet

TAXELS = SENSING_CAN_TAXELS.width  # 40
PAYLOAD_BYTES = TAXELS + 4 * CAN_PANELS  # 80
SENSING_CAN_FORMAT = FrameFormat("sensing_can", sync=b"\xa5\x43", has_count=False, data_length=PAYLOAD_BYTES)
MAX_RATE_HZ = SENSING_CAN_TAXELS.max_rate_hz
MIN_RATE_HZ = 1.0
COMMANDS: dict[str, str] = {
    "ID": "identity: device, model, serial, firmware, panels, elements, rate_hz, battery_mv",
    "START": "start streaming samples (sequence numbers restart at 0)",
    "STOP": "stop streaming",
    "RATE <hz>": f"sample rate, {MIN_RATE_HZ:g}..{MAX_RATE_HZ:g} Hz",
}


def pack_sample(taxels: np.ndarray, accel: np.ndarray) -> bytes:
    """The 80-byte payload of one sample (taxels (10, 4) uint8, accel (10, 3) 0..1023)."""
    a = np.asarray(accel, dtype=np.uint32).reshape(CAN_PANELS, 3) & 0x3FF
    words = a[:, 0] | (a[:, 1] << 10) | (a[:, 2] << 20)
    return np.asarray(taxels, dtype=np.uint8).tobytes() + words.astype("<u4").tobytes()


def unpack_samples(payloads: bytes) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Taxels (n, 10, 4), accel (n, 10, 3) and a validity mask (reserved bits clear) of n payloads."""
    raw = np.frombuffer(payloads, dtype=np.uint8).reshape(-1, PAYLOAD_BYTES)
    taxels = raw[:, :TAXELS].reshape(-1, *SENSING_CAN_TAXELS.shape)
    words = raw[:, TAXELS:].copy().view("<u4")
    accel = np.stack([words & 0x3FF, (words >> 10) & 0x3FF, (words >> 20) & 0x3FF], axis=2).astype(np.uint16)
    ok = ~np.any(words >> 30, axis=1)
    return taxels, accel, ok


class SensingCan(FramedSerialDevice):
    """Driver of the sensing can over its Bluetooth serial port (a pyserial URL).

    Records ``sensing_can/taxels`` and ``sensing_can/accel`` (same ``seq`` and
    ``t_ns`` per sample) at ``rate_hz`` (default 100). ``stats.dropped``
    counts lost samples (each would have carried both streams).
    """

    device = "sensing_can"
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
        for p, t, tx, ac, good in zip(packets, self.spread_stamps(len(packets), now, self.period_ns), taxels, accel, ok.tolist()):
            if good:
                seq = self._seq(p.seq)
                frames.append(self.frame(SENSING_CAN_TAXELS.name, t, seq, tx))
                frames.append(Frame(SENSING_CAN_ACCEL.name, t, seq, ac))  # a lost sample is one drop, not two
        return frames
