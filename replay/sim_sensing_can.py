"""The sensing can's firmware behaviour on a serial link (a new pseudo-terminal by default).

Answers ``ID``, ``START``, ``STOP``, ``RATE <hz>`` with ``R`` frames and bad
commands with ``E`` frames, and streams one data frame per sample at the
configured rate. Sample ``k`` after ``START`` carries the source's
``sensing_can/taxels`` and ``sensing_can/accel`` values at its schedule time
(``k / rate_hz`` by default).
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any

from acq_common.transports import SERIAL
from acq_synthetic.signals import SignalSource
from acq_wire.command_serving import CommandReader, CommandServer
from acq_wire.framing import format_fields
from acq_wire.link import SerialLink
from acq_wire.sensing_can import MAX_RATE_HZ, MIN_RATE_HZ, SENSING_CAN_FORMAT, pack_sample
from acq_wire.streaming import SerialSimulator
from formats.catalog import (
    CAN_ELEMENTS_PER_PANEL,
    CAN_PANELS,
    SENSING_CAN_ACCEL,
    SENSING_CAN_TAXELS,
)

from .garbage import FRAMED_KINDS, framed_lookalike
from .sim_tekscan import BlockReader


class SensingCanSimulator(CommandServer, SerialSimulator):
    """A simulated sensing can.

    ``skip_seqs``: sample numbers (from ``START``) the can skips, as if lost
    over Bluetooth; :meth:`inject` queues raw bytes to go out before the next
    sample; ``commands`` lists every command line received.
    """

    device = "sensing_can"
    transport = SERIAL
    has_serial_number = True  # open(serial=...) names the simulated unit
    default_rate_hz = SENSING_CAN_TAXELS.rate_hz

    @property
    def garbage_alphabet(self) -> bytes:
        """Delimiters and headers for ``--garbage`` (replay/garbage.py): the sync word and frame kinds."""
        return self.fmt.sync + FRAMED_KINDS

    def lookalike_record(self, rng) -> bytes:
        """A data frame with random contents for ``--garbage`` (replay/garbage.py)."""
        assert self.fmt.data_length is not None  # the can's data frames have one length
        return framed_lookalike(self.fmt, self.fmt.data_length, rng)

    def __init__(
        self,
        link: SerialLink,
        *,
        rate_hz: float = 100.0,
        source: Any = None,
        serial: str = "SIM-CAN-0001",
        keep_send_times: bool = False,
        schedule: Callable[[int], float | None] | None = None,
        skip_seqs: tuple[int, ...] = (),
    ) -> None:
        if not MIN_RATE_HZ <= rate_hz <= MAX_RATE_HZ:
            raise ValueError(f"sensing can simulator: rate must be {MIN_RATE_HZ:g}..{MAX_RATE_HZ:g} Hz, not {rate_hz}")
        super().__init__(link, rate_hz=rate_hz, keep_send_times=keep_send_times, schedule=schedule)
        self.source = source if source is not None else SignalSource("sensing_can")
        self.fmt = SENSING_CAN_FORMAT
        self.serial = serial
        self.skip_seqs = frozenset(skip_seqs)
        self.seq = 0
        self._n = 0
        self.commands: list[str] = []
        self._reader = CommandReader()
        self._injected = b""
        self._readers = self._make_readers()

    @property
    def identity(self) -> dict[str, Any]:
        return {
            "device": "sensing_can",
            "model": "HANDLE sensing can (simulated)",
            "serial": self.serial,
            "firmware": "1.0",
            "panels": CAN_PANELS,
            "elements": CAN_ELEMENTS_PER_PANEL,
            "rate_hz": f"{self.rate_hz:g}",
            "battery_mv": 3900,
        }

    def _make_readers(self) -> tuple[BlockReader, BlockReader]:
        blocks = self.schedule == self._fixed_rate  # a replay schedule: one time at a time
        return (
            BlockReader(self.source, SENSING_CAN_TAXELS.name, self.rate_hz, blocks=blocks),
            BlockReader(self.source, SENSING_CAN_ACCEL.name, self.rate_hz, blocks=blocks),
        )

    def start_streaming(self) -> None:
        super().start_streaming()
        self._n = 0  # samples since streaming (re)started: the index into the schedule

    # -- commands (CommandServer) --------------------------------------------
    def _cmd_id(self, args: list[str]) -> str:
        _no_arguments(args)
        return format_fields(self.identity)

    def _cmd_start(self, args: list[str]) -> str:
        _no_arguments(args)
        self.seq = 0
        self.start_streaming()
        return ""

    def _cmd_stop(self, args: list[str]) -> str:
        _no_arguments(args)
        self.stop_streaming()
        return ""

    def _cmd_rate(self, args: list[str]) -> str:
        hz = float(args[0]) if len(args) == 1 else float("nan")
        if not MIN_RATE_HZ <= hz <= MAX_RATE_HZ:
            raise ValueError(f"rate must be {MIN_RATE_HZ:g}..{MAX_RATE_HZ:g} Hz, got {' '.join(args)!r}")
        self.rate_hz = hz
        self._readers = self._make_readers()
        if self.streaming:
            self.start_streaming()
        return f"{hz:g}"

    # -- streaming ------------------------------------------------------------
    def record_seq(self, k: int) -> int:
        """The counter the last record carried (its true instant is noted under it)."""
        return self.seq - 1

    def next_record(self, t_s: float) -> bytes:
        if self.seq in self.skip_seqs:  # a lost sample keeps its time slot: the can's clock goes on
            self.seq += 1
            return b""
        taxels, accel = (r.values(self._n, t_s) for r in self._readers)
        self._n += 1
        junk, self._injected = self._injected, b""
        frame = self.fmt.encode_data(self.seq, pack_sample(taxels, accel))
        self.seq += 1
        return junk + frame

    def inject(self, data: bytes) -> None:
        """Send ``data`` raw, before the next sample (for corruption tests)."""
        self._injected += data


def _no_arguments(args: list[str]) -> None:
    if args:
        raise ValueError("no arguments expected")
