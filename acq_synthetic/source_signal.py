"""A known multichannel signal for an LSL outlet (replay/sim_lsl.py): every value follows
from the sample's index, so a recording can be checked sample for sample.

Channel 0 is the index itself (exact in float32 up to 2**24 samples: 4.6 h at 1 kHz);
channel c > 0 is a sine of c cycles per second, amplitude 100, offset c (float32 exact
after rounding to the stream's dtype).
"""

from __future__ import annotations

import numpy as np


def source_block(k0: int, n: int, channels: int, rate_hz: float, dtype: str = "float32") -> np.ndarray:
    """Samples ``k0 .. k0 + n - 1`` of the signal, shape (n, channels)."""
    k = np.arange(k0, k0 + n, dtype=np.float64)[:, None]
    c = np.arange(channels, dtype=np.float64)[None, :]
    out = 100.0 * np.sin(2 * np.pi * c * k / rate_hz) + c
    out[:, 0] = k[:, 0]
    return out.astype(dtype)
