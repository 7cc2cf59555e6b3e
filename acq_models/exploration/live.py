"""The exploration policies on a lab's live streams (``handle explore live``).

The clients publish decimated live samples of ``tekscan/pressure`` and
``polhemus/pose``. Presses are found as the softness model finds them (a
contact cycle above ``off`` that reaches ``on``, its press phase from onset to
the c_P peak with at least ``min_samples`` samples), online: a press is complete
at the first sample back at or below ``off``. Each press is fitted
(:func:`acq_models.softness.fit_press`), its likelihood under the softness model
updates the haptic grid at the tracker's (x, y), and pi_tar chooses the next
target. The target, the grid and the attention map are published under
``<prefix>/explore/``. Tracker positions at tactile times are interpolated
linearly from the pose samples received so far (held at the last one).
"""

from __future__ import annotations

import json
import queue
import signal
import sys
import threading
import time
from collections import deque
from dataclasses import dataclass, field

import numpy as np

from acq_common.cli import stop_at_end_of_input
from acq_common.errors import FitError, ModelError
from acq_common.messages import PROTOCOL_VERSION, Keys
from formats.regions import FingertipPad

from ..haptic_grid import HapticGrid
from ..softness import (
    ContactSeries,
    PressSegment,
    SoftnessModel,
    contact_features,
    fit_press,
    station_positions,
)
from .target import TargetConfig, decide

TACTILE = "tekscan/pressure"
POSE = "polhemus/pose"
MAX_LIVE_BYTES = 64 * 1024


class PressDetector:
    """Contact cycles found one sample at a time, as :func:`acq_models.softness.detect_presses` finds them in a series."""

    def __init__(self, off: float, on: float, min_samples: int) -> None:
        if not off < on:
            raise ModelError(f"off threshold ({off}) must be below on threshold ({on})")
        self.off, self.on, self.min_samples = off, on, min_samples
        self._cycle: list[tuple[int, float, float]] = []
        self.short = 0  # cycles that reached ``on`` with too few press samples

    def add(self, t_ns: int, c_p: float, c_a: float) -> list[tuple[int, float, float]] | None:
        """Feed one sample; the samples of a press when this sample ends it."""
        if c_p > self.off:
            self._cycle.append((t_ns, c_p, c_a))
            return None
        cycle, self._cycle = self._cycle, []
        if not cycle:
            return None
        cp = np.array([c[1] for c in cycle])
        if cp.max() < self.on:
            return None
        if int(np.argmax(cp)) + 1 < self.min_samples:
            self.short += 1
            return None
        return cycle


@dataclass
class LivePress:
    """One handled press and the decision it led to, as published."""

    number: int
    target: dict
    grid: dict
    attention: dict


@dataclass
class LiveExplorer:
    """Grid, path and policies of one live exploration."""

    model: SoftnessModel
    target_material: str
    grid: HapticGrid
    config: TargetConfig = field(default_factory=TargetConfig)
    pad: FingertipPad = field(default_factory=FingertipPad.load)
    station: int = 1
    z_sign: float = 1.0
    templates: dict = field(default_factory=dict)
    detector: PressDetector = field(default_factory=lambda: PressDetector(4.0, 40.0, 4))
    # How long (tactile time after the release) a press waits for tracker poses up to its peak: the two
    # streams come from different clients, and on a busy host one may lag the other.
    pose_wait_ns: int = 1_000_000_000

    def __post_init__(self) -> None:
        if self.target_material not in self.model.materials:
            raise ModelError(f"task material {self.target_material!r} is not one of the softness model's ({', '.join(self.model.materials)})")
        if tuple(self.grid.materials) != tuple(self.model.materials):
            raise ModelError("the grid's materials must be the softness model's")
        self._poses: deque[tuple[int, np.ndarray]] = deque(maxlen=4096)
        self._waiting: deque[tuple[list, int]] = deque()
        self.path: list[int] = []
        self.presses = 0
        self.skipped: list[str] = []
        self.received = {TACTILE: 0, POSE: 0}
        xc, yc = self.grid.cell_centres()
        self._centres = np.column_stack([np.tile(xc, len(yc)), np.repeat(yc, len(xc))])
        ny, nx = self.grid.shape
        self._d_max = float(np.hypot(nx * self.grid.cell_cm, ny * self.grid.cell_cm))

    def add_pose(self, t_ns: int, values) -> LivePress | None:
        """Feed one tracker sample; the published result when it lets a waiting press be handled."""
        xyz = station_positions(np.asarray(values, dtype=np.float64)[None], self.station)[0]
        self.received[POSE] += 1
        if np.all(np.isfinite(xyz)):
            self._poses.append((int(t_ns), xyz))
        return self._next_ready(None)

    def add_tactile(self, t_ns: int, values) -> LivePress | None:
        """Feed one tactile sample; the published result when it completes a press (or a waiting one's wait)."""
        self.received[TACTILE] += 1
        c_p, c_a = contact_features(self.pad.take(np.asarray(values, dtype=np.float64)[None]), self.pad.element_area_cm2)
        cycle = self.detector.add(int(t_ns), float(c_p[0]), float(c_a[0]))
        if cycle is not None:
            self._waiting.append((cycle, int(t_ns)))
        return self._next_ready(int(t_ns))

    def _next_ready(self, tactile_ns: int | None) -> LivePress | None:
        """Handle the oldest completed press once the poses reach its peak (or it waited ``pose_wait_ns``)."""
        if not self._waiting:
            return None
        cycle, end_ns = self._waiting[0]
        peak_ns = max(cycle, key=lambda c: c[1])[0]
        covered = not self._poses or self._poses[-1][0] >= peak_ns
        if covered or (tactile_ns is not None and tactile_ns - end_ns > self.pose_wait_ns):
            self._waiting.popleft()
            return self._press(cycle, end_ns)
        return None

    def _positions(self, t: np.ndarray) -> np.ndarray:
        pt = np.array([p[0] for p in self._poses], dtype=np.float64)
        px = np.array([p[1] for p in self._poses])
        return np.column_stack([np.interp(t.astype(np.float64), pt, px[:, k]) for k in range(3)])

    def _press(self, cycle, end_ns: int) -> LivePress | None:
        t = np.array([c[0] for c in cycle], dtype=np.int64)
        if not self._poses:
            self.skipped.append(f"press at t_ns {t[0]}: no tracker position received yet")
            return None
        cp = np.array([c[1] for c in cycle])
        series = ContactSeries(t, cp, np.array([c[2] for c in cycle]), self._positions(t))
        try:
            fit = fit_press(series, PressSegment(0, int(np.argmax(cp)), len(cp)), z_sign=self.z_sign)
            iy, ix = self.grid.cell_of(np.array([fit.x_cm]), np.array([fit.y_cm]))
        except (FitError, ModelError) as exc:
            peak = int(np.argmax(cp)) + 1
            self.skipped.append(f"press at t_ns {t[0]}: {exc} ({peak} samples to the peak over {(t[peak - 1] - t[0]) / 1e6:.0f} ms; "
                                f"indentation range {np.ptp(series.xyz[:peak, 2]):.3f} cm, "
                                f"area range {np.ptp(series.c_A[:peak]):.2f} cm2)")
            return None
        ll = self.model.press_log_likelihood([fit])
        if not np.all(np.isfinite(ll)):
            self.skipped.append(f"press at t_ns {t[0]}: likelihood not finite under the softness model")
            return None
        self.grid.update(fit.x_cm, fit.y_cm, ll)
        cell = int(iy[0] * self.grid.shape[1] + ix[0])
        self.path.append(cell)
        self.presses += 1
        target = self.model.materials.index(self.target_material)
        d = decide(self.grid.posterior, self.grid.explored, cell, self._centres[self.path], self._centres, self.templates,
                   target, self._d_max, self.config)
        return self._messages(fit, cell, d, end_ns)

    def _messages(self, fit, cell: int, d, end_ns: int) -> LivePress:
        nx = self.grid.shape[1]
        post = self.grid.posterior[cell // nx, cell % nx]
        nxt = self._centres[d.next_cell]
        head = {"v": PROTOCOL_VERSION, "press": self.presses, "press_end_ns": end_ns}
        target = {**head, "press_x_cm": fit.x_cm, "press_y_cm": fit.y_cm, "press_cell": [cell // nx, cell % nx],
                  "material": self.model.materials[int(np.argmax(post))], "posterior": dict(zip(self.model.materials, np.round(post, 6).tolist())),
                  "next_cell": [d.next_cell // nx, d.next_cell % nx], "next_x_cm": float(nxt[0]), "next_y_cm": float(nxt[1]),
                  "task_material": self.target_material, "without": list(self.config.off)}
        grid = {**head, "materials": list(self.grid.materials), "x0_cm": self.grid.x0, "y0_cm": self.grid.y0, "cell_cm": self.grid.cell_cm,
                "shape": list(self.grid.shape), "map": self.grid.map_index().tolist(), "entropy": np.round(self.grid.entropy(), 4).tolist(),
                "presses": self.grid.presses.tolist()}
        attention = {**head, "shape": list(self.grid.shape), "attention": np.round(d.attention, 8).tolist()}
        return LivePress(self.presses, target, grid, attention)


def _sample(payload: bytes) -> tuple[int, list]:
    if len(payload) > MAX_LIVE_BYTES:
        raise ValueError(f"live sample of {len(payload)} bytes")
    msg = json.loads(payload)
    return int(msg["t_ns"]), msg["values"]


def main(conf, keys: Keys, explorer: LiveExplorer, *, client: str = "*", max_presses: int = 0, stop: threading.Event | None = None,
         ready: threading.Event | _Announce | None = None, report=None) -> int:
    """Subscribe to the live streams, explore, publish; returns the number of presses handled."""
    import zenoh

    stop = stop or threading.Event()
    inbox: queue.SimpleQueue = queue.SimpleQueue()
    bad = [0]
    with zenoh.open(conf) as session:
        # The target is a command to whatever moves the finger: never dropped. Grid and attention are views.
        pubs = {w: session.declare_publisher(keys.explore(w), congestion_control=zenoh.CongestionControl.BLOCK if w == "target"
                                             else zenoh.CongestionControl.DROP) for w in ("target", "grid", "attention")}

        def on(stream):
            def handle(sample) -> None:
                inbox.put((stream, bytes(sample.payload.to_bytes())))
            return handle

        subs = [session.declare_subscriber(keys.live_stream(s, client), on(s)) for s in (TACTILE, POSE)]
        if ready is not None:
            ready.set()
        try:
            while not stop.is_set() and (max_presses <= 0 or explorer.presses < max_presses):
                try:
                    stream, payload = inbox.get(timeout=0.2)
                except queue.Empty:
                    continue
                try:
                    t_ns, values = _sample(payload)
                    result = (explorer.add_pose if stream == POSE else explorer.add_tactile)(t_ns, values)
                except (ValueError, KeyError, TypeError, IndexError, ModelError):
                    bad[0] += 1
                    continue
                if result is not None:
                    result.target["published_ns"] = time.time_ns()  # host clock, as the samples' stamps
                    for what, msg in (("target", result.target), ("grid", result.grid), ("attention", result.attention)):
                        pubs[what].put(json.dumps(msg, separators=(",", ":")))
                    if report:
                        report(result)
        finally:
            for sub in subs:
                sub.undeclare()
            for pub in pubs.values():
                pub.undeclare()
    explorer.skipped.extend([f"{bad[0]} live sample(s) could not be used (malformed or wrong shape)"] if bad[0] else [])
    return explorer.presses


def run_live_cli(args) -> int:
    """``handle explore live``."""
    from acq_common.zenoh_config import settings_from

    model = SoftnessModel.load(args.model)
    x0, x1, y0, y1 = args.extent
    grid = HapticGrid.create(model.materials, (x0, x1), (y0, y1), args.cell_cm)
    cfg = TargetConfig.without(args.without)
    explorer = LiveExplorer(model, args.material, grid, cfg, FingertipPad.load(args.pad), args.station, args.z_sign,
                            detector=PressDetector(args.off, args.on, args.min_samples))
    settings = settings_from(args)
    keys = Keys(settings.prefix)

    def report(r: LivePress) -> None:
        t = r.target
        print(f"press {r.number} at ({t['press_x_cm']:.1f}, {t['press_y_cm']:.1f}) cm: {t['material']}; "
              f"next target ({t['next_x_cm']:.1f}, {t['next_y_cm']:.1f}) cm -> {keys.explore('target')}", flush=True)

    stop = threading.Event()
    if args.exit_with_stdin:
        threading.Thread(target=stop_at_end_of_input, args=(stop,), name="stdin-watch", daemon=True).start()
    previous = signal.signal(signal.SIGTERM, lambda *_: stop.set())
    listening = _Announce(f"exploring for the borders of {args.material}: listening on {keys.live_stream(TACTILE, args.client)} "
                          f"and {keys.live_stream(POSE, args.client)} (Ctrl-C stops)")
    try:
        main(settings.client_config(), keys, explorer, client=args.client, max_presses=args.presses, stop=stop,
             ready=listening, report=report)
    except KeyboardInterrupt:
        pass
    finally:
        signal.signal(signal.SIGTERM, previous)
    for note in explorer.skipped:
        print(f"skipped {note}", file=sys.stderr)
    short = explorer.detector.short
    print(f"{explorer.presses} presses explored, {len(explorer.skipped)} skipped, {short} contact(s) with fewer than "
          f"{explorer.detector.min_samples} press samples; "
          f"{explorer.received[TACTILE]} tactile and {explorer.received[POSE]} pose samples received", flush=True)
    return 0


class _Announce:
    """A ``ready`` for :func:`main` that prints its line once the subscriptions stand."""

    def __init__(self, line: str) -> None:
        self.line = line

    def set(self) -> None:
        print(self.line, flush=True)
