"""Simulated experiments: one physical scenario drives every stream consistently.

Two scenarios, both signal sources with the interface of
:class:`acq_synthetic.signals.SignalSource` (``block(stream_name, t_s) -> values``
in catalog dtype and shape, ``t_s`` seconds since the start), so simulators
and synthetic writers can record them through real files:

- :class:`SoftnessScenario`: a fingertip doing press-and-release cycles on
  materials. Hertz-like contact: with indentation d (cm) the pad's summed
  pressure is c_P = k d^(3/2) (k the material's stiffness, raw units per
  cm^1.5) and the contact is a disc of radius sqrt(R d) (R the fingertip's
  radius of curvature), so the area grows with depth. It drives the 16
  fingertip-pad elements of ``tekscan/pressure`` (Hertz pressure profile
  over the disc) and station 1 of ``polhemus/pose`` (Liberty frame, +Z down:
  z = surface + d while pressing, lifted between presses).
- :class:`GraspScenario`: a timed sequence of grasp primitives. Each
  primitive has an activation level per hand region; the scenario turns
  levels into ``tekscan/pressure`` element values and a consistent
  ``cyberglove/joints`` flexion (fingers in contact are flexed).

Streams a scenario does not model come from the default SignalSource.
:func:`write_recording` records a scenario through ``formats.open_writer``.
"""

from __future__ import annotations

import os
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from typing import Unpack

import numpy as np

import formats
from formats.catalog import CYBERGLOVE_SENSORS_22, stream
from formats.regions import (
    NO_CONTACT,
    PRIMITIVES,
    TACTILE_STREAM,
    FingertipPad,
    RegionTable,
)

from .recordings import HeaderIds, SyntheticDevice, synth_header, write_synthetic
from .signals import SignalSource

TRACKER_STREAM = "polhemus/pose"
GLOVE_STREAM = "cyberglove/joints"


class _Fallback:
    """Defaults for streams a scenario does not model."""

    def __init__(self, seed: int) -> None:
        self._seed = seed
        self._sources: dict[str, SignalSource] = {}

    def block(self, name: str, t_s: np.ndarray) -> np.ndarray:
        dev = stream(name).device
        if dev not in self._sources:
            self._sources[dev] = SignalSource(dev, seed=self._seed)
        return self._sources[dev].block(name, t_s)


def _noise(seed: int, tag: int, t: np.ndarray, shape: tuple[int, ...], scale: float) -> np.ndarray:
    """Repeatable noise for a block, keyed by its first time (like SignalSource)."""
    key = int(t[0] * 1e6) if len(t) else 0
    return np.random.default_rng([seed, tag, key & 0xFFFFFFFF]).normal(0.0, scale, size=shape)


def _to_dtype(name: str, raw: np.ndarray) -> np.ndarray:
    spec = stream(name)
    if spec.dtype.kind in "iu":
        lo, hi = spec.value_range
        raw = np.clip(np.rint(raw), lo, hi)
    return raw.astype(spec.dtype).reshape((len(raw), *spec.shape))


# --- softness -------------------------------------------------------------------
@dataclass(frozen=True)
class Material:
    """A reference material: ``stiffness`` k in c_P = k d^(3/2) (raw counts per cm^1.5)."""

    name: str
    stiffness: float


# Three reference materials of increasing hardness.
REFERENCE_MATERIALS: tuple[Material, ...] = (
    Material("soft", 1000.0),
    Material("medium", 3000.0),
    Material("hard", 8000.0),
)


@dataclass(frozen=True)
class Press:
    """One press-and-release cycle at (x, y): lasts ``duration_s``, then a pause moving to the next."""

    t_start: float
    duration_s: float
    pause_s: float
    x: float
    y: float
    material: int
    stiffness: float
    peak_force: float
    radius_cm: float
    offset: tuple[float, float]

    @property
    def depth_cm(self) -> float:
        return (self.peak_force / self.stiffness) ** (2.0 / 3.0)


class SoftnessScenario:
    """Press-and-release cycles of the index fingertip on materials.

    ``material_at(x, y) -> index into materials`` says what is under each
    position; :meth:`calibration` and :meth:`two_material_object` build the
    two experiments of the softness model.
    """

    def __init__(
        self,
        presses: Sequence[Press],
        materials: Sequence[Material],
        *,
        surface_z: float = 25.0,
        hover_cm: float = 0.5,
        station: int = 1,
        seed: int = 0,
        pad: FingertipPad | None = None,
        tracker_noise_cm: float = 0.003,
        element_noise: float = 1.0,
    ) -> None:
        if not presses:
            raise ValueError("a softness scenario needs at least one press")
        self.presses = list(presses)
        self.materials = tuple(materials)
        self.surface_z = surface_z
        self.hover_cm = hover_cm
        self.station = station
        self.seed = seed
        self.pad = pad or FingertipPad.load()
        self.tracker_noise_cm = tracker_noise_cm
        self.element_noise = element_noise
        self._fallback = _Fallback(seed)
        self._starts = np.array([p.t_start for p in self.presses])
        rows, cols = self.pad.elements.shape
        pitch = self.pad.pitch_cm
        u = (np.arange(cols) - (cols - 1) / 2) * pitch
        v = (np.arange(rows) - (rows - 1) / 2) * pitch
        self._uv = np.stack(np.meshgrid(u, v), axis=-1).reshape(-1, 2)  # element centres, row by row

    @property
    def duration_s(self) -> float:
        last = self.presses[-1]
        return last.t_start + last.duration_s + last.pause_s

    # -- construction ------------------------------------------------------------
    @staticmethod
    def _plan(positions, material_of, materials, rng, t0: float = 0.5) -> list[Press]:
        out, t = [], t0
        for x, y in positions:
            m = material_of(x, y)
            dur = float(rng.uniform(1.6, 2.4))
            out.append(Press(
                t, dur, float(rng.uniform(0.4, 0.7)), float(x), float(y), m,
                materials[m].stiffness * float(rng.normal(1.0, 0.04)), float(rng.uniform(500.0, 900.0)),
                float(rng.normal(1.5, 0.05)), (float(rng.uniform(-0.12, 0.12)), float(rng.uniform(-0.12, 0.12))),
            ))
            t += out[-1].duration_s + out[-1].pause_s
        return out

    @classmethod
    def calibration(cls, material: Material, presses: int = 10, *, seed: int = 0, at: tuple[float, float] = (30.0, 0.0), **kw) -> "SoftnessScenario":
        """``presses`` presses on one reference material, around one spot."""
        rng = np.random.default_rng(seed)
        pos = [(at[0] + rng.normal(0, 0.2), at[1] + rng.normal(0, 0.2)) for _ in range(presses)]
        return cls(cls._plan(pos, lambda x, y: 0, [material], rng), [material], seed=seed, **kw)

    @classmethod
    def two_material_object(
        cls,
        materials: tuple[Material, Material],
        positions: Sequence[tuple[float, float]],
        material_at: Callable[[float, float], int],
        *,
        seed: int = 0,
        **kw,
    ) -> "SoftnessScenario":
        """Presses at ``positions`` on an object whose material at (x, y) is ``material_at(x, y)`` (0 or 1)."""
        rng = np.random.default_rng(seed)
        return cls(cls._plan(positions, material_at, list(materials), rng), list(materials), seed=seed, **kw)

    # -- kinematics ------------------------------------------------------------------
    def _state(self, t: np.ndarray):
        """Per time: press index, penetration s (cm, > 0 is indentation), x, y."""
        i = np.clip(np.searchsorted(self._starts, t, side="right") - 1, 0, len(self.presses) - 1)
        p = self.presses
        start = self._starts[i]
        dur = np.array([q.duration_s for q in p])[i]
        depth = np.array([q.depth_cm for q in p])[i]
        tau = t - start
        in_cycle = (tau >= 0) & (tau <= dur)
        phase = np.clip(tau / dur, 0.0, 1.0)
        s = -self.hover_cm + (self.hover_cm + depth) * (0.5 - 0.5 * np.cos(2 * np.pi * phase))
        s = np.where(in_cycle, s, -self.hover_cm)
        x = np.array([q.x for q in p])[i]
        y = np.array([q.y for q in p])[i]
        # during the pause after press i, glide towards press i+1
        nxt = np.minimum(i + 1, len(p) - 1)
        pause = np.array([q.pause_s for q in p])[i]
        glide = np.clip((tau - dur) / np.maximum(pause, 1e-9), 0.0, 1.0)
        glide = np.where(tau > dur, 0.5 - 0.5 * np.cos(np.pi * glide), 0.0)
        x = x + glide * (np.array([q.x for q in p])[nxt] - x)
        y = y + glide * (np.array([q.y for q in p])[nxt] - y)
        return i, s, x, y

    def pad_values(self, t: np.ndarray) -> np.ndarray:
        """Pad element values (n, 16) as floats before quantisation."""
        i, s, _, _ = self._state(t)
        d = np.clip(s, 0.0, None)
        k = np.array([q.stiffness for q in self.presses])[i]
        radius = np.array([q.radius_cm for q in self.presses])[i]
        off = np.array([q.offset for q in self.presses])[i]
        a = np.sqrt(radius * d)  # contact disc radius
        r2 = np.sum((self._uv[None, :, :] - off[:, None, :]) ** 2, axis=2)
        with np.errstate(divide="ignore", invalid="ignore"):
            prof = np.sqrt(np.clip(1.0 - r2 / np.where(a > 0, a * a, 1.0)[:, None], 0.0, None))
        prof = np.where((a > 0)[:, None], prof, 0.0)
        total = prof.sum(axis=1)
        force = k * d**1.5
        vals = np.where(total[:, None] > 0, prof * (force / np.where(total > 0, total, 1.0))[:, None], 0.0)
        noise = _noise(self.seed, 1, t, vals.shape, self.element_noise)
        return np.where(vals > 0, np.maximum(vals + noise, 1.0), 0.0)

    def block(self, name: str, t_s: np.ndarray) -> np.ndarray:
        """Values of ``name`` at times ``t_s`` (catalog dtype and shape)."""
        t = np.asarray(t_s, dtype=np.float64).reshape(-1)
        if name == TACTILE_STREAM:
            out = np.zeros((len(t), stream(name).width))
            out[:, self.pad.elements.ravel()] = self.pad_values(t)
            return _to_dtype(name, out)
        if name == TRACKER_STREAM:
            _, s, x, y = self._state(t)
            pose = np.full((len(t), *stream(name).shape), np.nan)
            xyz = np.stack([x, y, self.surface_z + s], axis=1) + _noise(self.seed, 2, t, (len(t), 3), self.tracker_noise_cm)
            pose[:, self.station - 1, 0:3] = xyz
            pose[:, self.station - 1, 3:7] = (1.0, 0.0, 0.0, 0.0)
            return _to_dtype(name, pose)
        return self._fallback.block(name, t)


# --- grasp ------------------------------------------------------------------------
# Activation level (0 NotActive, 1 LowActive, 2 HighActive) per region, in the
# order of the shipped region table: thumb distal/proximal, then distal/middle/
# proximal of index, middle, ring, little, then palm.
PRIMITIVE_PATTERNS: dict[str, tuple[int, ...]] = {
    "Primitive_1": (2, 0, 2, 0, 0, 0, 0, 0, 0, 0, 0, 0, 0, 0, 0),  # pinch: distal thumb + index
    "Primitive_2": (2, 1, 2, 1, 0, 2, 1, 0, 0, 0, 0, 0, 0, 0, 0),  # tripod: distal thumb, index, middle
    "Primitive_3": (1, 2, 1, 2, 2, 1, 2, 2, 1, 2, 2, 1, 1, 2, 2),  # power: palm and whole fingers
    "Primitive_4": (2, 1, 0, 2, 1, 0, 0, 0, 0, 0, 0, 0, 0, 0, 0),  # lateral: thumb on side of index
    "Primitive_5": (0, 2, 2, 2, 1, 2, 2, 1, 2, 2, 1, 1, 1, 0, 1),  # cylindrical: fingers wrap, palm light
    "Primitive_6": (0, 0, 2, 2, 0, 2, 2, 0, 2, 2, 0, 1, 1, 0, 0),  # hook: fingers only
    "Primitive_7": (0,) * 15,  # no contact
}
_LEVEL_MEAN = {0: (0.0, 4.0), 1: (40.0, 160.0), 2: (205.0, 240.0)}


class GraspScenario:
    """A sequence of ``(primitive, duration_s)`` segments, held one after the other.

    Per segment each region's level is the primitive's pattern, except that
    with probability ``flip`` it is one level off (people grasp differently
    each time); the region's intensity is drawn inside the level's range and
    spread over its elements with fixed per-element gains. Segments cross-fade
    over ``ramp_s``.
    """

    def __init__(self, segments: Sequence[tuple[str, float]], *, seed: int = 0, flip: float = 0.08, ramp_s: float = 0.1, regions: RegionTable | None = None) -> None:
        if not segments:
            raise ValueError("a grasp scenario needs at least one segment")
        self.segments = [(p, float(d)) for p, d in segments]
        unknown = {p for p, _ in self.segments} - set(PRIMITIVE_PATTERNS)
        if unknown:
            raise ValueError(f"unknown primitives {sorted(unknown)}")
        self.seed = seed
        self.ramp_s = ramp_s
        self.regions = regions or RegionTable.load()
        rng = np.random.default_rng(seed)
        self._ends = np.cumsum([d for _, d in self.segments])
        self._starts = self._ends - np.array([d for _, d in self.segments])
        levels = np.array([PRIMITIVE_PATTERNS[p] for p, _ in self.segments])
        if self.regions.n_regions != levels.shape[1]:
            raise ValueError("the scenario's patterns need the 15-region table")
        step = np.where(rng.random(levels.shape) < flip, rng.choice([-1, 1], size=levels.shape), 0)
        step[levels.sum(axis=1) == 0] = 0  # no contact stays no contact
        self.levels = np.clip(levels + step, 0, 2)
        lo: np.ndarray = np.vectorize(lambda v: _LEVEL_MEAN[v][0])(self.levels)
        hi: np.ndarray = np.vectorize(lambda v: _LEVEL_MEAN[v][1])(self.levels)
        self.intensity = rng.uniform(lo, hi)  # (n_seg, 15)
        width = stream(TACTILE_STREAM).width
        self._gain = np.clip(rng.normal(1.0, 0.06, size=width), 0.85, 1.15)
        self._gain[self.regions.region_of < 0] = 0.0
        self._fallback = _Fallback(seed)

    @classmethod
    def demonstration(cls, primitive: str, seconds: float = 3.0, **kw) -> "GraspScenario":
        """One primitive held for ``seconds`` (a labelled training run)."""
        return cls([(primitive, seconds)], **kw)

    @property
    def duration_s(self) -> float:
        return float(self._ends[-1])

    def labels_at(self, t_s: np.ndarray) -> list[str]:
        """The primitive being held at each time."""
        i = np.clip(np.searchsorted(self._ends, np.asarray(t_s), side="right"), 0, len(self.segments) - 1)
        return [self.segments[k][0] for k in i]

    def _region_intensity(self, t: np.ndarray) -> np.ndarray:
        i = np.clip(np.searchsorted(self._ends, t, side="right"), 0, len(self.segments) - 1)
        cur = self.intensity[i]
        prev = self.intensity[np.maximum(i - 1, 0)]
        w: np.ndarray | float = 1.0
        if self.ramp_s > 0:
            w = np.clip((t - self._starts[i]) / self.ramp_s, 0.0, 1.0)[:, None]
        return prev + (cur - prev) * w

    def block(self, name: str, t_s: np.ndarray) -> np.ndarray:
        t = np.asarray(t_s, dtype=np.float64).reshape(-1)
        if name == TACTILE_STREAM:
            reg = self._region_intensity(t)
            elem = reg[:, np.maximum(self.regions.region_of, 0)] * self._gain[None, :]
            noise = _noise(self.seed, 3, t, elem.shape, 2.0)
            return _to_dtype(name, np.where(elem > 1.0, elem + noise, 0.0))
        if name == GLOVE_STREAM:
            return _to_dtype(name, self._glove(t))
        return self._fallback.block(name, t)

    def _glove(self, t: np.ndarray) -> np.ndarray:
        """Joint bytes: each finger flexes with the mean activation of its regions (0..255 -> rest..full)."""
        reg = self._region_intensity(t) / 255.0
        names = self.regions.names
        flex = np.zeros((len(t), len(CYBERGLOVE_SENSORS_22)))
        for j, sensor in enumerate(CYBERGLOVE_SENSORS_22):
            finger = sensor.split("_")[0]
            cols = [k for k, n in enumerate(names) if n.startswith(finger + "_")]
            if finger in ("palm", "wrist") or not cols:
                flex[:, j] = 0.3 * reg[:, names.index("palm")] if "palm" in names else 0.0
            elif "abduction" in sensor:
                flex[:, j] = 0.2 * reg[:, cols].mean(axis=1)
            else:
                flex[:, j] = reg[:, cols].mean(axis=1)
        return 60.0 + 150.0 * flex + _noise(self.seed, 4, t, flex.shape, 0.7)


# --- task demonstrations --------------------------------------------------------------
def task_segments(task: str, cycles: int = 4, *, seed: int = 0) -> list[tuple[str, float]]:
    """Primitive segments of a simulated demonstration of ``task`` ("reorientation" or "displacement").

    Reorientation (Task I) cycles grasp and release: P1, P5, P7, ...;
    displacement/elevation (Task II) holds power grasps: P3, P5, P3, ... with
    a release only at the start and the end.
    """
    rng = np.random.default_rng(seed)
    if task == "reorientation":
        cycle = ["Primitive_1", "Primitive_5", NO_CONTACT]
        segs = [(p, float(rng.uniform(1.0, 2.0))) for _ in range(cycles) for p in cycle]
    elif task == "displacement":
        segs = [(NO_CONTACT, float(rng.uniform(0.8, 1.5)))]
        segs += [(p, float(rng.uniform(2.0, 3.5))) for k in range(cycles) for p in (["Primitive_3", "Primitive_5"][k % 2],)]
        segs.append((NO_CONTACT, float(rng.uniform(0.8, 1.5))))
    else:
        raise ValueError(f"unknown task {task!r}; use 'reorientation' or 'displacement'")
    return segs


# --- recording through real files ---------------------------------------------------------
class Shifted:
    """A source seen ``offset_s`` later: ``block(name, t) = source.block(name, t + offset_s)``.

    For a client that starts recording after another one: its sample times
    count from its own start, the scenario's from the first client's.
    """

    def __init__(self, source, offset_s: float) -> None:
        self.source = source
        self.offset_s = offset_s

    def block(self, name: str, t_s: np.ndarray) -> np.ndarray:
        return self.source.block(name, np.asarray(t_s, dtype=np.float64) + self.offset_s)


def write_recording(
    path: str | os.PathLike,
    source,
    device: str,
    streams: dict[str, float],
    seconds: float,
    *,
    start_ns: int = 1_767_225_600_000_000_000,
    client_id: str = "",
    seed: int = 0,
    clock_skew_ns: int = 0,
    **ids: Unpack[HeaderIds],
) -> int:
    """Record ``seconds`` of ``source`` for ``device`` into ``path`` (format by suffix).

    ``streams`` maps stream name -> rate (Hz); each stream is a separate
    SyntheticDevice clock with its own rate. Clock records (NTP status and
    coordinator offset probes) are written like a live client's. A client
    clock ``clock_skew_ns`` ahead of the coordinator stamps every sample that
    much late and its offset probes measure ``-clock_skew_ns`` (the value to
    add to a client time, docs/time.md). Returns the number of samples written.
    """
    written = 0
    header = synth_header(device, streams=list(streams), client_id=client_id or device, seed=seed, **ids)
    header.device_info = {"model": "simulated scenario", "source": type(source).__name__}
    header.config = {"simulated": True, "seed": seed, "rates_hz": dict(streams)}
    dev = SyntheticDevice(header, seed=seed, start_ns=start_ns + clock_skew_ns)
    dev.source = source
    dev.rates = {name: float(rate) for name, rate in streams.items()}
    dev.clock_skew_ns = clock_skew_ns
    with formats.open_writer(path, header) as writer:
        written = write_synthetic(writer, dev, seconds, block_s=1.0)
    return written


def record_softness_run(
    run_dir: str | os.PathLike,
    scenario: SoftnessScenario,
    *,
    fmt: str = "mcap",
    tactile_hz: float = 50.0,
    tracker_hz: float = 30.0,
    start_ns: int = 1_767_225_600_000_000_000,
    tracker_start_delay_ns: int = 13_000_000,
    tracker_clock_skew_ns: int = 0,
) -> tuple[str, str]:
    """Two clients' files of one run: ``tekscan.<fmt>`` (pad at 50 Hz) and ``polhemus.<fmt>`` (30 Hz).

    The tracker client starts ``tracker_start_delay_ns`` later; its clock can
    be ``tracker_clock_skew_ns`` ahead of the coordinator (and the tactile client's).
    """
    os.makedirs(run_dir, exist_ok=True)
    tac = os.path.join(run_dir, f"tekscan.{fmt}")
    trk = os.path.join(run_dir, f"polhemus.{fmt}")
    write_recording(tac, scenario, "tekscan", {TACTILE_STREAM: tactile_hz}, scenario.duration_s, start_ns=start_ns, client_id="tekscan")
    write_recording(
        trk, Shifted(scenario, tracker_start_delay_ns / 1e9), "polhemus", {TRACKER_STREAM: tracker_hz}, scenario.duration_s - tracker_start_delay_ns / 1e9,
        start_ns=start_ns + tracker_start_delay_ns, client_id="polhemus", clock_skew_ns=tracker_clock_skew_ns,
    )
    return tac, trk


def record_grasp(path: str | os.PathLike, scenario: GraspScenario, *, rate_hz: float = 500.0, start_ns: int = 1_767_225_600_000_000_000, seed: int = 0) -> str:
    """A Tekscan recording of a grasp scenario at ``rate_hz`` (the lab's 500 Hz by default)."""
    write_recording(path, scenario, "tekscan", {TACTILE_STREAM: rate_hz}, scenario.duration_s, start_ns=start_ns, seed=seed)
    return os.fspath(path)


__all__ = [
    "Material", "REFERENCE_MATERIALS", "Press", "SoftnessScenario", "PRIMITIVE_PATTERNS", "GraspScenario",
    "task_segments", "Shifted", "write_recording", "record_softness_run", "record_grasp", "PRIMITIVES",
]
