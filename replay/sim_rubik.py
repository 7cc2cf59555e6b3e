"""Simulator of the instrumented Rubik cube: its CAN frames on a python-can bus.

Like the cube, it streams as soon as it runs (there are no commands): every
period it sends the frames of one cube sample (18 with the packaged DBC),
encoded from the same DBC the driver decodes with, on an absolute schedule
(sample ``k`` is due ``schedule(k)`` seconds after start, ``k / rate_hz`` by
default, so per-tick overhead never accumulates into drift). A sample the
thread is too late for is skipped, so that, as on the cube, the bursts of two
samples are always separated by more than half a period of silence. Values
come from ``source`` a block at a time, for the samples' scheduled times. ``schedule(k)`` returns ``None`` when there is
nothing more to send (a replayed recording); ``anchor`` (a
``time.monotonic()`` value; a replaying simulator waits for it) is the instant schedule
times count from, so several simulators keep their relative timing.

Use ``interface="virtual"`` (default, a fresh channel name) in tests, or
``interface="socketcan", channel="vcan0"`` on a vcan bus::

    with RubikSimulator.open(rate_hz=100) as sim:
        cube = RubikCube(**sim.driver_config)
"""

from __future__ import annotations

import functools
import math
import threading
import time
import uuid
from collections.abc import Callable
from typing import Any

import numpy as np

from acq_common.errors import DeviceOpenError
from acq_common.priority import raise_hardware_priority
from acq_common.transports import CAN
from acq_wire.rubik import DEFAULT_BITRATE, CubeLayout, load_layout, resolve_bus_config
from acq_wire.streaming import SimulatorThread

BLOCK_S = 0.1  # source values are computed for this much time at once
# A sample more than this many periods late is skipped: sending it would put two
# samples back to back, which the cube never does (its samples are periodic bursts).
LATE_PERIODS = 0.25
# Nor does a burst start sooner than this many periods (or scheduled spacings,
# if shorter) after the previous one ended (a starved thread can stretch a
# burst): receivers may rely on the silence between samples.
MIN_IDLE_PERIODS = 0.6
# One CAN frame with 8 data bytes at 1 Mbit/s, stuff bits included (about 130 bits).
FRAME_TIME_S = 130e-6


class RubikSimulator(SimulatorThread):
    """Sends cube samples on a python-can bus from its own thread.

    ``records_sent`` counts cube samples, ``frames_sent`` CAN frames,
    ``send_errors`` frames the bus refused (e.g. a full transmit queue),
    ``samples_skipped`` samples not sent because the thread was too late for
    them on a starved machine (only with ``skip_late``, the default except on
    python-can's lossless ``virtual`` bus). With ``keep_send_times``, ``sent_ns[i]`` is the
    wall-clock time just before the last frame of the ``i``-th sent sample
    was sent, and ``sent_index[i]`` that sample's number ``k``.
    """

    device = "rubik"
    transport = CAN
    has_serial_number = False

    def __init__(
        self,
        bus: Any,
        *,
        driver_config: dict[str, Any],
        rate_hz: float,
        source: Any,
        layout: CubeLayout,
        keep_send_times: bool = False,
        schedule: Callable[[int], float | None] | None = None,
        skip_late: bool = True,
        drift_ppm: float = 0.0,
        keep_truth: bool = False,
    ) -> None:
        self.bus = bus
        self.drift_ppm = float(drift_ppm)  # the cube's clock against the host's (see SerialSimulator)
        self.truth: list[tuple[int, int]] | None = [] if keep_truth else None
        self.skip_late = skip_late
        self.driver_config = driver_config
        self.rate_hz = float(rate_hz)
        self.source = source
        self.layout = layout
        self.keep_send_times = keep_send_times
        self.records_sent = 0
        self.frames_sent = 0
        self.send_errors = 0
        self.sent_ns: list[int] = []
        self.sent_index: list[int] = []
        self.samples_skipped = 0
        self.replaying = schedule is not None
        self.schedule = schedule or self._fixed_rate
        self._anchor: float | None = None
        self._anchored = threading.Event()
        self._init_thread()
        self._block_n = max(1, math.ceil(self.rate_hz * BLOCK_S))

    @classmethod
    def open(
        cls,
        *,
        rate_hz: float | None = None,
        source: Any = None,
        interface: str = "virtual",
        channel: Any = None,
        keep_send_times: bool = False,
        schedule: Callable[[int], float | None] | None = None,
        bitrate: int = DEFAULT_BITRATE,
        dbc: str | None = None,
        skip_late: bool | None = None,
        drift_ppm: float = 0.0,
        keep_truth: bool = False,
        **bus_kwargs: Any,
    ) -> "RubikSimulator":
        """Open the bus (a new ``virtual`` channel by default); not yet sending."""
        import can

        from acq_synthetic.signals import SignalSource

        if channel is None:
            channel = f"rubik-sim-{uuid.uuid4().hex[:8]}" if interface == "virtual" else "vcan0"
        config = resolve_bus_config(interface, channel, bitrate=bitrate, **bus_kwargs)
        layout = load_layout(dbc)
        if config["interface"] == "virtual":
            # Frames carry the times they would have on the wire (see _send), not when Python got round to them.
            config = {**config, "preserve_timestamps": True}
        try:
            bus = can.Bus(**config)
        except (can.CanError, OSError, ValueError, ImportError) as exc:
            hint = " (create it: modprobe vcan; ip link add dev vcan0 type vcan; ip link set up vcan0)" \
                if config["interface"] == "socketcan" else ""
            raise DeviceOpenError(
                f"rubik simulator: cannot open CAN bus {config['interface']}:{config['channel']}: {exc}{hint}"
            ) from exc
        driver_config: dict[str, Any] = {"interface": config["interface"], "channel": config["channel"]}
        if dbc:
            driver_config["dbc"] = dbc
        return cls(
            bus,
            driver_config=driver_config,
            rate_hz=rate_hz or layout.specs[0].rate_hz,
            source=source if source is not None else SignalSource("rubik"),
            layout=layout,
            keep_send_times=keep_send_times,
            schedule=schedule,
            # python-can's virtual bus loses no frame, so a late sample is sent late rather than
            # lost; on a kernel bus a burst can overflow the receive buffer and mix samples.
            skip_late=config["interface"] != "virtual" if skip_late is None else skip_late,
            drift_ppm=drift_ppm,
            keep_truth=keep_truth,
        )

    # -- running ------------------------------------------------------------
    def _release(self) -> None:
        self.bus.shutdown()

    @property
    def slots_done(self) -> int:
        """Slots of its schedule behind it: samples sent and samples missed."""
        return self.records_sent + self.samples_skipped

    @property
    def anchor(self) -> float | None:
        return self._anchor

    @anchor.setter
    def anchor(self, value: float | None) -> None:
        self._anchor = value
        if value is not None:
            self._anchored.set()

    def run(self) -> None:
        """Send samples on schedule until stopped or the schedule ends.

        A cube has no start command: it sends from power-on. A replaying one
        (given a schedule) waits until it is given its anchor, so that a
        recording is not played out before the run it is replayed into.
        """
        raise_hardware_priority("rubik simulator")  # it plays hardware: keep its timing
        if self.replaying:
            while not self._anchored.wait(0.1):
                if self._stop.is_set():
                    return
        t0 = self.anchor if self.anchor is not None else time.monotonic()
        period = 1.0 / self.rate_hz
        pace = 1.0 / (1.0 + self.drift_ppm * 1e-6)  # host seconds per second of the cube's clock
        wall0 = time.time_ns() - time.monotonic_ns()
        k, last_end, last_t = 0, -math.inf, -math.inf
        block_start = 0
        times: list[float] = []
        block: list[list[Any]] = []
        while not self._stop.is_set():
            if k >= block_start + len(block):
                # blocks are contiguous: every sample is taken from the source, sent or not
                block_start += len(block)
                times, block = self._frames(block_start)
                if not block:
                    break  # the schedule is finished
                continue  # computing took time: look at the clock again
            t_k = times[k - block_start]
            if k == 0 and self.anchor is not None:
                t0 = self.anchor  # an anchor moved before the first sample (see SerialSimulator.anchor)
            # a sample goes out once its last frame's wire time has passed, so every frame carries
            # its wire time (none capped at "now" by a Python quicker than the wire)
            span = (len(block[k - block_start]) - 1) * FRAME_TIME_S
            lag = time.monotonic() - (t0 + t_k * pace) - span
            if lag < 0:
                if self._stop.wait(min(-lag, 0.5)):
                    break
                continue
            idle = time.monotonic() - last_end
            if self.skip_late and (lag > LATE_PERIODS * period or idle < MIN_IDLE_PERIODS * min(t_k - last_t, period)):
                self.samples_skipped += 1  # like the cube: a sample missed now is never sent
            else:
                due_ns = wall0 + int((t0 + t_k * pace) * 1e9)
                if self.truth is not None:
                    self.truth.append((k, due_ns))
                self._send(k, block[k - block_start], due_ns / 1e9)
                last_end, last_t = time.monotonic(), t_k
            k += 1

    def _frames(self, start: int) -> tuple[list[float], list[list[Any]]]:
        """Times and CAN messages of the samples of the block at ``start`` (the source is called once per stream)."""
        times = []
        for k in range(start, start + self._block_n):
            t = self.schedule(k)
            if t is None:
                break
            times.append(float(t))
        if not times:
            return [], []
        t_s = np.array(times)
        sent_message = _sent_message_class()
        values = {spec.name: self.source.block(spec.name, t_s) for spec in self.layout.specs}
        frames = [
            [sent_message(arbitration_id=m.frame_id, is_extended_id=m.is_extended, data=data)
             for m, data in self.layout.encode(sample)]
            for sample in self.layout.join(values)
        ]
        return times, frames

    def _fixed_rate(self, k: int) -> float:
        return k / self.rate_hz

    def _send(self, k: int, messages: list[Any], due_s: float) -> None:
        import can

        # On the wire a cube's sample starts when it is due, whenever Python gets round to it
        # (a kernel bus stamps frames itself, on arrival: there lateness shows, as for a late cube).
        t0 = min(due_s, time.time())
        for i, msg in enumerate(messages):
            # a real cube sends a sample's frames back to back, one frame time apart on the wire
            # (never later than now: Python may be quicker than the wire)
            msg.timestamp = min(t0 + i * FRAME_TIME_S, time.time())
            if self.keep_send_times and i == len(messages) - 1:
                self.sent_ns.append(int(msg.timestamp * 1e9))
                self.sent_index.append(k)
            try:
                self.bus.send(msg, timeout=0.1)
            except can.CanError:
                self.send_errors += 1
                continue
            self.frames_sent += 1
        self.records_sent += 1


@functools.lru_cache(maxsize=None)
def _sent_message_class() -> type:
    import can

    class SentMessage(can.Message):
        """A frame the simulator never changes once sent: a bus's copy of it needs only its own
        data (python-can's virtual bus deep-copies every frame, a third of the simulator's time)."""

        __slots__ = ()

        def __deepcopy__(self, memo: Any) -> "can.Message":
            return can.Message(timestamp=self.timestamp, arbitration_id=self.arbitration_id,
                               is_extended_id=self.is_extended_id, is_remote_frame=self.is_remote_frame,
                               is_error_frame=self.is_error_frame, channel=self.channel, dlc=self.dlc,
                               data=bytearray(self.data), is_fd=self.is_fd, is_rx=self.is_rx,
                               bitrate_switch=self.bitrate_switch, error_state_indicator=self.error_state_indicator)

    return SentMessage
