"""The sensing can's protocol: its frame format, commands and sample payload (docs/framings.md).

The driver (:mod:`acq_clients.devices.sensing_can`) unpacks payloads; the
simulator (:mod:`replay.sim_sensing_can`) packs them.
"""

from __future__ import annotations

import numpy as np

from acq_wire.framing import FrameFormat
from formats.catalog import CAN_PANELS, SENSING_CAN_TAXELS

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
