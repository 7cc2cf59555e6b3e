"""A recorded file as a signal source: simulators replay its frames, at its timing.

:class:`RecordedSource` has the signal-source interface (``block(stream,
t_s)``) plus ``schedule(k)``, the send time of the device's k-th record in
seconds from the first recorded sample (divided by ``speed``). A simulator
driven by both sends exactly the recorded values at the recorded relative
times. Streams a device sends together (e.g. ``rubik/taxels`` and
``rubik/accel``) are read in step by a cursor per stream, so samples that
share a timestamp are never confused.

A stream stamped from the device's own clock (the recording holds device-clock
fits, and its ``seq`` is the counter that clock counts) is replayed on the
recorded device times: sample ``k`` is due at its counter times the recording's
mean period (its host-time span over its counter span), so the replayed device
counts as steadily as the recorded one did, and the recorded counter it carries
agrees with when it is sent. The recorded ``t_ns`` are the host's estimate of
those instants, and carry that estimate's errors; sent at them, the replayed
counter would wobble against its own clock. A stream whose counter did not run
steadily (it went back, or its times leave the counter's line by more than
``STEADY_NS``: a reset, an outage the counter did not count) is replayed at its
recorded ``t_ns``.
"""

from __future__ import annotations

import numpy as np

from acq_common.errors import ReplayError
from formats.catalog import DEFAULT_STREAMS
from formats.recording import Recording

STEADY_NS = 50_000_000  # recorded times this far off the counter's line: the counter did not run steadily


def device_instants(recording: Recording, name: str) -> np.ndarray:
    """The instants (ns, host clock) of stream ``name``'s samples by its device's own clock: where it
    was stamped from its device's counter and that counter ran steadily, the counter at the
    recording's mean period from its first sample (the recorded ``t_ns`` are the host's estimate
    of these, with its errors); otherwise its recorded ``t_ns``."""
    s = recording.streams[name]
    device_clock = any(c.kind == "device" for c in recording.clock)
    if not device_clock or len(s) < 2 or not np.all(np.diff(s.seq) > 0):
        return s.t_ns
    recorded = (s.t_ns - s.t_ns[0]).astype(np.float64)  # (floats near 1e18 would lose nanoseconds)
    counts = (s.seq - s.seq[0]).astype(np.float64)
    steady = counts * (recorded[-1] / counts[-1])
    if np.abs(steady - recorded).max() > STEADY_NS:
        return s.t_ns
    return s.t_ns[0] + np.rint(steady).astype(np.int64)


class RecordedSource:
    """Values and timing of one recording, for a simulator of its device."""

    def __init__(self, recording: Recording, *, speed: float = 1.0) -> None:
        if speed <= 0:
            raise ReplayError(f"speed must be positive, not {speed}")
        self.recording = recording
        self.device = recording.device
        self.speed = float(speed)
        self.primary = self._primary_stream()
        firsts = [int(s.t_ns[0]) for s in recording.streams.values() if len(s)]
        self.t0_ns = min(firsts)
        self._rel = {
            name: (device_instants(recording, name) - self.t0_ns).astype(np.float64) / 1e9 / self.speed
            for name in recording.streams
        }
        self._cursor = dict.fromkeys(recording.streams, 0)

    def _primary_stream(self) -> str:
        streams = self.recording.streams
        candidates = [n for n in streams if len(streams[n])]
        if not candidates:
            raise ReplayError(f"{self.recording.path}: no samples to replay")
        for name in DEFAULT_STREAMS[self.device]:
            if name in candidates:
                return name
        return candidates[0]

    @property
    def replayed_streams(self) -> tuple[str, ...]:
        """Streams this source replays as recorded (device-generated counters included)."""
        return tuple(self.recording.streams)

    def __len__(self) -> int:
        return len(self.recording.streams[self.primary])

    @property
    def duration_s(self) -> float:
        return float(self._rel[self.primary][-1])

    def schedule(self, k: int) -> float | None:
        rel = self._rel[self.primary]
        return float(rel[k]) if k < len(rel) else None

    def rate_hz(self) -> float:
        """Mean recorded rate of the primary stream (for simulators that need a nominal rate)."""
        n = len(self)
        return (n - 1) / self.duration_s if n > 1 and self.duration_s > 0 else 1.0

    def block(self, name: str, t_s: np.ndarray) -> np.ndarray:
        """The recorded samples of ``name`` scheduled at ``t_s`` (consecutive, from ``t_s[0]``).

        ``t_s[0]`` is looked up among the scheduled times, so a simulator that
        restarts its schedule replays from the start again. A query at any
        other time (a device answering a single-record poll while not
        streaming, for example) gets the next sample without consuming it, so
        polls never shift the replayed sequence.
        """
        data = self.recording.streams.get(name)
        if data is None:
            raise ReplayError(f"{self.recording.path}: no stream {name} to replay")
        t = np.atleast_1d(np.asarray(t_s, dtype=np.float64))
        rel = self._rel[name]
        start = self._scheduled_index(name, float(t[0]))
        if start is None:  # a poll: peek, never consume
            peek = min(self._cursor[name], len(rel) - 1)
            return np.repeat(data.values[peek : peek + 1], len(t), axis=0)
        stop = start + len(t)
        if stop > len(rel):
            raise ReplayError(f"{self.recording.path}: {name} has no sample left at t={t[-1]:.6f} s")
        self._cursor[name] = stop
        return data.values[start:stop]

    def _scheduled_index(self, name: str, t: float) -> int | None:
        """Index of the sample scheduled at ``t``; among equal times, the next one not yet sent."""
        rel = self._rel[name]
        cursor = self._cursor[name]
        if cursor < len(rel) and abs(rel[cursor] - t) <= 1e-9:  # the usual case: the next sample
            return cursor
        lo = int(np.searchsorted(rel, t - 1e-9, "left"))
        hi = int(np.searchsorted(rel, t + 1e-9, "right"))
        if lo >= hi:
            return None
        cursor = self._cursor[name]
        return cursor if lo <= cursor < hi else lo
