"""The Tekscan Grip simulator: the real bridge server with a synthetic SDK backend.

The vendor's TekAPI SDK and the VersaTek hardware cannot exist in tests or CI,
so :class:`SyntheticBackend` stands in for them. It is the **only mocked part
of the system**: everything after it (the bridge's command handling, framing,
the serial link, the driver) is the code a lab runs with the real SDK.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any

import numpy as np

from acq_common.errors import BridgeError
from acq_common.transports import SERIAL
from acq_synthetic.signals import SignalSource, sample_times
from acq_wire.link import SerialLink
from acq_wire.tekscan import DEFAULT_PERIOD_US, MIN_PERIOD_US
from acq_wire.tekscan_bridge import (
    BridgeServer,
    SensorInfo,
    TcpServerLink,
    TekscanBackend,
    parse_listen,
)
from formats.catalog import TEKSCAN_ELEMENTS, TEKSCAN_PRESSURE

from .garbage import FRAMED_KINDS, framed_lookalike

BLOCK = 32  # samples computed per source call on a fixed-rate schedule


class BlockReader:
    """Values of one stream for record ``k`` at time ``t_s``, fetched from the source.

    With ``blocks`` (a fixed-rate schedule, ``t_s == k / rate_hz``) values
    come from blocks of ``BLOCK`` samples starting at multiples of ``BLOCK``;
    otherwise (a replay schedule) each time is asked for on its own, in order.
    """

    def __init__(self, source: Any, name: str, rate_hz: float, *, blocks: bool = True) -> None:
        self.source = source
        self.name = name
        self.rate_hz = rate_hz
        self.blocks = blocks
        self._start = -1
        self._block: np.ndarray | None = None

    def values(self, k: int, t_s: float) -> np.ndarray:
        if not self.blocks:
            return self.source.block(self.name, np.array([t_s]))[0]
        start = k - k % BLOCK
        if start != self._start or self._block is None:
            self._block = self.source.block(self.name, sample_times(self.rate_hz, start, BLOCK))
            self._start = start
        return self._block[k - start]


class SyntheticBackend(TekscanBackend):
    """Stand-in for the TekAPI SDK: one simulated Grip sensor fed by a signal source.

    Frame ``k`` after ``START`` carries the source's ``tekscan/pressure``
    values at ``t_s`` (``k * period`` on the default schedule). It remembers
    every setting it is given so tests can check the bridge forwarded them.
    ``blocks`` false (a replay schedule) asks the source for each frame's time.
    """

    def __init__(
        self, source: Any = None, *, serial: str = "SIM-GRIP-0001", sensors: int = 1, blocks: bool = True
    ) -> None:
        self.source = source if source is not None else SignalSource("tekscan")
        self.sensor_list = [SensorInfo(f"grip{i}", f"{serial}-{i}" if i else serial) for i in range(sensors)]
        self.initialized = False
        self.claimed: tuple[str, str] | None = None
        self.period_us = DEFAULT_PERIOD_US
        self.sensitivity = 0
        self.files: dict[str, str] = {}
        self.blocks = blocks
        self._k = 0
        self._reader = BlockReader(self.source, TEKSCAN_PRESSURE.name, 1e6 / self.period_us, blocks=blocks)

    def initialize(self) -> None:
        self.initialized = True

    def sensors(self) -> list[SensorInfo]:
        return list(self.sensor_list)

    def claim(self, sensor_id: str, map_file: str) -> int:
        self.claimed = (sensor_id, map_file)
        return TEKSCAN_ELEMENTS

    def set_period_us(self, period_us: int) -> None:
        if period_us < MIN_PERIOD_US:
            raise BridgeError(f"period {period_us} us is faster than the hardware")
        self.period_us = period_us
        self._reader = BlockReader(self.source, TEKSCAN_PRESSURE.name, 1e6 / period_us, blocks=self.blocks)

    def set_sensitivity(self, level: int) -> None:
        self.sensitivity = level

    def load_equilibration(self, path: str) -> None:
        self._load("equilibration", path, ".equ")

    def load_calibration(self, path: str) -> None:
        self._load("calibration", path, ".cal")

    def _load(self, what: str, path: str, suffix: str) -> None:
        if not path.lower().endswith(suffix):
            raise BridgeError(f"{path}: not a {suffix} {what} file")
        self.files[what] = path

    def start_capture(self) -> None:
        self._k = 0

    def capture(self, t_s: float) -> bytes:
        values = self._reader.values(self._k, t_s)
        self._k += 1
        return np.asarray(values, dtype=np.uint8).tobytes()


class TekscanBridgeSimulator(BridgeServer):
    """The bridge server with the synthetic backend, on a new pseudo-terminal by default.

    ``skip_seqs``: frame numbers (counted from ``START``) the bridge skips, as
    if those frames were lost. :meth:`inject` queues raw bytes (garbage) to go
    out before the next frame.
    """

    transport = SERIAL
    has_serial_number = True  # open(serial=...) names the simulated unit

    @property
    def garbage_alphabet(self) -> bytes:
        """Delimiters and headers for ``--garbage`` (replay/garbage.py): the sync word and frame kinds."""
        return self.fmt.sync + FRAMED_KINDS

    def lookalike_record(self, rng: np.random.Generator) -> bytes:
        """A data frame with random contents for ``--garbage`` (replay/garbage.py)."""
        return framed_lookalike(self.fmt, self.elements, rng)  # a frame holds the sensor's elements

    @classmethod
    def open(
        cls,
        *,
        rate_hz: float | None = None,
        source: Any = None,
        url: str | None = None,
        keep_send_times: bool = False,
        schedule: Callable[[int], float | None] | None = None,
        skip_seqs: tuple[int, ...] = (),
        listen: str | None = None,
        serial: str = "SIM-GRIP-0001",
        drift_ppm: float = 0.0,
        keep_truth: bool = False,
        **options: Any,
    ) -> "TekscanBridgeSimulator":
        """A simulator on a new pseudo-terminal (or on ``url``, or listening on TCP
        ``listen="127.0.0.1:0"`` as a bridge on another machine would), not yet running."""
        link: TcpServerLink | SerialLink
        if listen is not None:
            link = TcpServerLink(*parse_listen(listen))
        else:
            link = SerialLink.open(url, baudrate=3_000_000)
        period_us = round(1e6 / rate_hz) if rate_hz else DEFAULT_PERIOD_US
        try:
            sim = cls(
                link,
                SyntheticBackend(source, serial=serial, blocks=schedule is None),
                period_us=period_us,
                keep_send_times=keep_send_times,
                schedule=schedule,
                **options,
            )
        except BaseException:
            link.close()
            raise
        sim.skip_seqs = frozenset(skip_seqs)
        sim.drift_ppm = float(drift_ppm)
        sim.truth = [] if keep_truth else None
        return sim

    skip_seqs: frozenset[int] = frozenset()
    _injected: bytes = b""

    def inject(self, data: bytes) -> None:
        """Send ``data`` raw, before the next frame (for corruption tests)."""
        self._injected += data

    def next_record(self, t_s: float) -> bytes:
        if self.seq in self.skip_seqs:  # a lost frame keeps its time slot: the device's clock goes on
            self.seq += 1
            return b""
        junk, self._injected = self._injected, b""
        return junk + super().next_record(t_s)
