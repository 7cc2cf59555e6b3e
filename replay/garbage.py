"""Line noise for the serial simulators: ``handle simulate DEVICE --garbage RATE``.

``RATE`` is bursts per second, on average: burst arrivals are a Poisson process (random
gaps with mean ``1 / RATE``), and each burst goes out raw just before the device's next
record (its simulator's ``inject``), so it reaches the driver in the same write as a real
record. The bursts take turns among three kinds:

- ``random``: 1 to :data:`MAX_BURST` bytes, uniform over 0..255;
- ``delimiters``: as many bytes, each either one of the protocol's record delimiters and
  headers (the simulator's ``garbage_alphabet``: the glove's NUL, ``S`` and ``G``; the
  Liberty's ``LY``, CR and LF; the framed devices' sync word and frame kinds) or a random
  byte: pieces of garbage that a parser splits as it splits records;
- ``lookalike``: one record of the protocol's shape with random contents (the simulator's
  ``lookalike_record(rng)``: header, length and delimiter right, a framed device's checksum
  right too), the garbage only the driver's checks of values, counters and the device's
  clock can tell apart.

A simulator offers garbage by declaring those two; no device is named here.

A lab checking its cabling runs a simulator with ``--garbage`` against its client: every
burst must show as parse errors or rejected frames in ``handle status``, the run's verdict
and ``handle inspect``, and none as a sample.
"""

from __future__ import annotations

import threading
from typing import Any

import numpy as np

from acq_wire.framing import KIND_DATA, KIND_ERROR, KIND_REPLY, FrameFormat

MAX_BURST = 64
KINDS = ("random", "delimiters", "lookalike")
FRAMED_KINDS = bytes([KIND_DATA, KIND_REPLY, KIND_ERROR])  # the frame kinds of the project's framing


def framed_lookalike(fmt: FrameFormat, size: int, rng: np.random.Generator) -> bytes:
    """A data frame of the project's framing with random counter and contents (its checksum right)."""
    return fmt.encode_data(int(rng.integers(0, 1 << 16)), rng.bytes(size))


class GarbageInjector:
    """Sends bursts of garbage into a running serial simulator at ``rate`` bursts per second.

    ``bursts`` counts them by kind and ``bytes_sent`` their bytes. :meth:`start` runs it on a
    thread of its own until :meth:`stop`; :meth:`burst` makes one (for tests that place it).
    """

    def __init__(self, device: str, sim: Any, rate: float, *, seed: int | None = None) -> None:
        if not hasattr(sim, "garbage_alphabet") or not hasattr(sim, "lookalike_record"):
            raise ValueError(f"--garbage is for the serial devices, whose simulators make line noise; not {device}")
        if not rate > 0:
            raise ValueError(f"the garbage rate must be positive, not {rate}")
        self.device, self.sim, self.rate = device, sim, float(rate)
        self.rng = np.random.default_rng(seed)
        self.bursts = dict.fromkeys(KINDS, 0)
        self.bytes_sent = 0
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None

    def burst(self) -> bytes:
        """The next burst (the kinds take turns)."""
        kind = KINDS[sum(self.bursts.values()) % len(KINDS)]
        self.bursts[kind] += 1
        if kind == "lookalike":
            return self.sim.lookalike_record(self.rng)
        n = int(self.rng.integers(1, MAX_BURST + 1))
        data = self.rng.integers(0, 256, n, dtype=np.uint8)
        if kind == "delimiters":
            alphabet = np.frombuffer(self.sim.garbage_alphabet, dtype=np.uint8)
            pick = self.rng.random(n) < 0.5
            data[pick] = self.rng.choice(alphabet, int(pick.sum()))
        return data.tobytes()

    def start(self) -> "GarbageInjector":
        self._thread = threading.Thread(target=self._run, name=f"garbage-{self.device}", daemon=True)
        self._thread.start()
        return self

    def stop(self) -> None:
        self._stop.set()
        if self._thread is not None:
            self._thread.join(timeout=5)

    def _run(self) -> None:
        while not self._stop.wait(float(self.rng.exponential(1.0 / self.rate))):
            data = self.burst()
            self.bytes_sent += len(data)
            self.sim.inject(data)
