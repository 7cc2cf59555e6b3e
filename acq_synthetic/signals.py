"""Realistic synthetic signals for every catalog stream, computed a block at a time.

``SignalSource(device).block(stream, t_s)`` returns the values of ``stream`` at
the times ``t_s`` (seconds since start, a numpy array). The motions are smooth,
repeatable for a seed, and within the catalog's value ranges:

- tekscan: grasp-and-release cycles pressing finger and palm areas;
- cyberglove: the hand flexing through grasps (joints move together);
- polhemus: stations moving on slow 3-D trajectories with turning orientation;
- rubik, sensing_can: touches wandering over faces/panels, accelerometers
  showing gravity plus the motion of the object.

Each stream's signal is a method of :class:`SignalSource` listed in
:data:`SIGNALS`, the table keyed by stream name that a new stream's entry joins.

Scenario modules (see ``models``) may drive the same streams with physically
consistent values; this module is the default for simulators and ``handle synth``.
"""

from __future__ import annotations

from collections.abc import Callable

import numpy as np

from acq_common.errors import UnknownStreamError
from formats.catalog import StreamSpec, device_streams, stream

GRASP_PERIOD_S = 2.0


def _cycle(t: np.ndarray, period: float, phase: float = 0.0) -> np.ndarray:
    """Smooth 0..1..0 activation with the given period (raised cosine)."""
    return 0.5 - 0.5 * np.cos(2 * np.pi * (t / period + phase))


def _cycle_at(t: float, period: float, phase: float = 0.0) -> float:
    """:func:`_cycle` at one time: the same number (the same operations, numpy's cosine), without
    numpy's cost per call of each on an array of one."""
    return float(0.5 - 0.5 * np.cos(2 * np.pi * (t / period + phase)))


class SignalSource:
    """Deterministic synthetic values for one device."""

    def __init__(self, device: str, *, seed: int = 0) -> None:
        self.device = device
        self.specs = {s.name: s for s in device_streams(device)}
        rng = np.random.default_rng(seed)
        self._noise_seed = int(rng.integers(2**31))
        self._phases = rng.uniform(0, 1, size=64)
        self._tek_weights = rng.uniform(0.3, 1.0, size=stream("tekscan/pressure").width)
        # What does not depend on the time, kept: a simulator asks for one record at a time
        self._plans: dict[str, tuple[StreamSpec, Callable, bool]] = {}  # stream -> (spec, signal, integer)
        self._ramps: dict[tuple[float, float, int], np.ndarray] = {}

    def block(self, name: str, t_s: np.ndarray) -> np.ndarray:
        plan = self._plans.get(name)
        if plan is None:
            plan = self._plans[name] = self._plan(name)
        spec, fn, integer = plan
        t = np.asarray(t_s, dtype=np.float64)
        raw = fn(self, spec, t)
        if integer:
            lo, hi = spec.value_range
            raw = np.clip(np.rint(raw), lo, hi)
        return raw.astype(spec.dtype).reshape((len(t), *spec.shape))

    def _plan(self, name: str) -> tuple[StreamSpec, Callable, bool]:
        spec = self.specs[name] if name in self.specs else stream(name)
        try:
            fn = SIGNALS[spec.name]
        except KeyError:
            raise UnknownStreamError(f"no synthetic signal for stream {spec.name!r}: add its entry to "
                                     "acq_synthetic.signals.SIGNALS") from None
        return spec, fn, spec.dtype.kind in "iu"

    def _ramp(self, first: float, last: float, width: int) -> np.ndarray:
        """``np.linspace(first, last, width)``, computed once (read only: shared by every call)."""
        key = (first, last, width)
        ramp = self._ramps.get(key)
        if ramp is None:
            ramp = self._ramps[key] = np.linspace(first, last, width)
            ramp.flags.writeable = False
        return ramp

    def _noise(self, t: np.ndarray, width: int, scale: float) -> np.ndarray:
        rng = np.random.default_rng([self._noise_seed, int(t[0] * 1e6) if len(t) else 0])
        return rng.normal(0.0, scale, size=(len(t), width))

    # -- Tekscan ---------------------------------------------------------------
    def _tekscan_pressure(self, spec: StreamSpec, t: np.ndarray) -> np.ndarray:
        # Elements come in contiguous areas (fingers then palm); each area is
        # pressed in turn during a grasp cycle.
        areas = np.array_split(np.arange(spec.width), 8)
        out = np.zeros((len(t), spec.width))
        for k, idx in enumerate(areas):
            act = _cycle(t, GRASP_PERIOD_S, self._phases[k] * 0.3) ** 2
            out[:, idx] = act[:, None] * 230.0 * self._tek_weights[idx]
        return out + np.abs(self._noise(t, spec.width, 2.0))

    # -- CyberGlove ------------------------------------------------------------
    def _glove(self, spec: StreamSpec, t: np.ndarray) -> np.ndarray:
        grasp = _cycle_at(float(t[0]), GRASP_PERIOD_S) if len(t) == 1 else _cycle(t, GRASP_PERIOD_S)[:, None]
        rest = self._ramp(60, 90, spec.width)
        span = self._ramp(120, 90, spec.width)
        return rest + span * grasp + self._noise(t, spec.width, 0.7)

    def _cyberglove_status(self, spec: StreamSpec, t: np.ndarray) -> np.ndarray:
        return np.zeros((len(t), 1))

    # -- Polhemus ----------------------------------------------------------------
    def _polhemus_pose(self, spec: StreamSpec, t: np.ndarray) -> np.ndarray:
        n_st = spec.shape[0]
        out = np.empty((len(t), n_st, 7))
        for s in range(n_st):
            w = 2 * np.pi * (0.2 + 0.05 * s)
            ph = 2 * np.pi * self._phases[s]
            out[:, s, 0] = 30 + 10 * np.cos(w * t + ph)
            out[:, s, 1] = 5 * s + 10 * np.sin(w * t + ph)
            out[:, s, 2] = 15 + 3 * np.sin(2 * w * t)
            half = 0.5 * (0.6 * np.sin(w * t + ph))  # yaw oscillation as a quaternion
            out[:, s, 3] = np.cos(half)
            out[:, s, 4] = 0.0
            out[:, s, 5] = 0.0
            out[:, s, 6] = np.sin(half)
        return out.reshape(len(t), -1)

    def _polhemus_counters(self, spec: StreamSpec, t: np.ndarray) -> np.ndarray:
        ms = np.floor(t * 1000.0)
        frame = np.floor(t * spec.rate_hz)
        return np.repeat(np.stack([ms, frame], axis=1)[:, None, :], spec.shape[0], axis=1).reshape(len(t), -1)

    # -- touch devices -----------------------------------------------------------
    def _touch(self, spec: StreamSpec, t: np.ndarray, peak: float) -> np.ndarray:
        groups, per = spec.shape
        hot = (np.floor(t / GRASP_PERIOD_S).astype(int)[:, None] + np.arange(groups)[None, :]) % groups
        act = _cycle(t, GRASP_PERIOD_S)[:, None] * (hot < 2)
        vals = np.repeat(act, per, axis=1) * peak * np.tile(self._ramp(0.6, 1.0, per), groups)
        return vals + np.abs(self._noise(t, spec.width, peak * 0.004))

    def _accel(self, spec: StreamSpec, t: np.ndarray, one_g: float, zero: float) -> np.ndarray:
        groups = spec.shape[0]
        tilt = 0.3 * np.sin(2 * np.pi * t / (2 * GRASP_PERIOD_S))[:, None]
        ang = 2 * np.pi * np.arange(groups)[None, :] / groups
        x = zero + one_g * np.cos(ang) * np.cos(tilt)
        y = zero + one_g * np.sin(ang) * np.cos(tilt)
        z = zero + one_g * np.sin(tilt) + np.zeros_like(ang)
        return np.stack([x, y, z], axis=2).reshape(len(t), -1) + self._noise(t, spec.width, one_g * 0.01)

    def _rubik_taxels(self, spec: StreamSpec, t: np.ndarray) -> np.ndarray:
        return 200 + self._touch(spec, t, 3000.0)

    def _rubik_accel(self, spec: StreamSpec, t: np.ndarray) -> np.ndarray:
        return self._accel(spec, t, one_g=1024.0, zero=2048.0)

    def _sensing_can_taxels(self, spec: StreamSpec, t: np.ndarray) -> np.ndarray:
        return self._touch(spec, t, 220.0)

    def _sensing_can_accel(self, spec: StreamSpec, t: np.ndarray) -> np.ndarray:
        return self._accel(spec, t, one_g=256.0, zero=512.0)


# stream -> the SignalSource method that makes its values (self, spec, t_s) -> (n, width) floats
SIGNALS: dict[str, Callable[[SignalSource, StreamSpec, np.ndarray], np.ndarray]] = {
    "tekscan/pressure": SignalSource._tekscan_pressure,
    "cyberglove/joints": SignalSource._glove,
    "cyberglove/joints18": SignalSource._glove,
    "cyberglove/status": SignalSource._cyberglove_status,
    "polhemus/pose": SignalSource._polhemus_pose,
    "polhemus/counters": SignalSource._polhemus_counters,
    "rubik/taxels": SignalSource._rubik_taxels,
    "rubik/accel": SignalSource._rubik_accel,
    "sensing_can/taxels": SignalSource._sensing_can_taxels,
    "sensing_can/accel": SignalSource._sensing_can_accel,
}


def sample_times(rate_hz: float, start: int, count: int) -> np.ndarray:
    """Times in seconds of samples ``start .. start+count-1`` at ``rate_hz``."""
    return np.arange(start, start + count, dtype=np.float64) / rate_hz
