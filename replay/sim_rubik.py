"""Simulator of the instrumented Rubik cube: its CAN frames on a python-can bus.

Like the cube, it streams as soon as it runs (there are no commands): every
period it sends the frames of one cube sample (18 with the packaged DBC),
encoded from the same DBC the driver decodes with, on an absolute schedule
(sample ``k`` is due ``k / rate_hz`` seconds after start, so per-tick overhead
never accumulates into drift); a sample the thread is too late for is skipped,
never sent back to back with the next one. Values come from ``source`` a block at a time;
sample ``k`` has source time ``k / rate_hz``.

Use ``interface="virtual"`` (default, a fresh channel name) in tests, or
``interface="socketcan", channel="vcan0"`` on a vcan bus::

    with RubikSimulator.open(rate_hz=100) as sim:
        cube = RubikCube(**sim.driver_config)
"""

from __future__ import annotations

import math
import threading
import time
import uuid
from typing import Any

import numpy as np

from acq_clients.devices.rubik import DEFAULT_BITRATE, CubeLayout, load_layout, resolve_bus_config

BLOCK_S = 0.1  # source values are computed for this much time at once
# A sample more than this many periods late is skipped: sending it would put two
# samples back to back, which the cube never does (its samples are periodic bursts).
LATE_PERIODS = 0.25


class RubikSimulator:
    """Sends cube samples on a python-can bus from its own thread.

    ``records_sent`` counts cube samples, ``frames_sent`` CAN frames,
    ``send_errors`` frames the bus refused (e.g. a full transmit queue),
    ``samples_skipped`` samples not sent because the thread was too late for
    them (a starved machine). With ``keep_send_times``, ``sent_ns[i]`` is the
    wall-clock time just before the last frame of the ``i``-th sent sample
    was sent, and ``sent_index[i]`` that sample's number ``k``.
    """

    device = "rubik"

    def __init__(
        self,
        bus: Any,
        *,
        driver_config: dict[str, Any],
        rate_hz: float,
        source: Any,
        layout: CubeLayout,
        keep_send_times: bool = False,
    ) -> None:
        self.bus = bus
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
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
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
        bitrate: int = DEFAULT_BITRATE,
        dbc: str | None = None,
        **bus_kwargs: Any,
    ) -> "RubikSimulator":
        """Open the bus (a new ``virtual`` channel by default); not yet sending."""
        import can

        from .signals import SignalSource

        if channel is None:
            channel = f"rubik-sim-{uuid.uuid4().hex[:8]}" if interface == "virtual" else "vcan0"
        config = resolve_bus_config(interface, channel, bitrate=bitrate, **bus_kwargs)
        layout = load_layout(dbc)
        bus = can.Bus(**config)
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
        )

    # -- running ------------------------------------------------------------
    def start(self) -> "RubikSimulator":
        """Start sending in a background thread until :meth:`stop`."""
        self._thread = threading.Thread(target=self.run, name="sim-rubik", daemon=True)
        self._thread.start()
        return self

    def stop(self) -> None:
        """Stop sending and close the bus."""
        self._stop.set()
        if self._thread is not None:
            self._thread.join(timeout=5)
        self.bus.shutdown()

    def __enter__(self) -> "RubikSimulator":
        return self.start()

    def __exit__(self, *exc: Any) -> None:
        self.stop()

    def run(self) -> None:
        """Send samples at ``rate_hz`` until stopped."""
        t0 = time.monotonic()
        k = 0
        block_start, block = 0, self._frames(0)
        while not self._stop.is_set():
            lag = time.monotonic() - (t0 + k / self.rate_hz)
            if lag < 0:
                if self._stop.wait(-lag):
                    break
                continue
            if not block_start <= k < block_start + self._block_n:
                block_start = k - k % self._block_n
                block = self._frames(block_start)
                continue  # computing took time: look at the clock again
            if lag > LATE_PERIODS / self.rate_hz:  # like the cube: a sample missed now is never sent
                skip_to = math.ceil((time.monotonic() - t0) * self.rate_hz)
                self.samples_skipped += skip_to - k
                k = skip_to
                continue
            self._send(k, block[k - block_start])
            k += 1

    def _frames(self, start: int) -> list[list[Any]]:
        """CAN messages of samples ``start .. start + block`` (source called once per stream)."""
        import can

        t_s = np.arange(start, start + self._block_n, dtype=np.float64) / self.rate_hz
        values = {spec.name: self.source.block(spec.name, t_s) for spec in self.layout.specs}
        samples = self.layout.join(values)
        return [
            [can.Message(arbitration_id=m.frame_id, is_extended_id=m.is_extended, data=data)
             for m, data in self.layout.encode(sample)]
            for sample in samples
        ]

    def _send(self, k: int, messages: list[Any]) -> None:
        import can

        for i, msg in enumerate(messages):
            if self.keep_send_times and i == len(messages) - 1:
                self.sent_ns.append(time.time_ns())
                self.sent_index.append(k)
            try:
                self.bus.send(msg, timeout=0.1)
            except can.CanError:
                self.send_errors += 1
                continue
            self.frames_sent += 1
        self.records_sent += 1
