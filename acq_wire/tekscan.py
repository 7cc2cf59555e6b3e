"""The Tekscan bridge's frame stream: its frame format, commands and limits (docs/framings.md).

The bridge (:mod:`acq_wire.tekscan_bridge`) serves it; the driver
(:mod:`acq_clients.devices.tekscan`) reads it.
"""

from __future__ import annotations

from .framing import FrameFormat

TEKSCAN_FORMAT = FrameFormat("tekscan", sync=b"\xa5\x54", has_count=True)
MIN_PERIOD_US = 1176  # 850 Hz, the VersaTek's fastest rate
MAX_PERIOD_US = 1_000_000
SENSITIVITY_RANGE = (1, 40)
DEFAULT_PERIOD_US = 2000  # 500 Hz
DEFAULT_SENSITIVITY = 20
COMMANDS: dict[str, str] = {
    "ID": "identity: sensor, serial, model, map, elements, period_us, rate_hz, sensitivity, equilibration, calibration",
    "SENSORS": "ids of the sensors the SDK enumerated",
    "START": "start streaming data frames (sequence numbers restart at 0)",
    "STOP": "stop streaming",
    "PERIOD <us>": f"frame period in microseconds, {MIN_PERIOD_US}..{MAX_PERIOD_US}",
    "RATE <hz>": "frame rate; the bridge sets the period to round(1e6 / hz) us",
    "SENS <n>": f"sensitivity {SENSITIVITY_RANGE[0]}..{SENSITIVITY_RANGE[1]}",
    "EQU <file>": "load an equilibration file (.equ)",
    "CAL <file>": "load a calibration file (.cal)",
}
