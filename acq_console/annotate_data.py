"""What the annotation page shows of a collected session: runs, camera views, signals, notes and labels.

Every time the page sees counts in nanoseconds from the run's scheduled start on the
coordinator's clock (the timebase of labels, notes and markers), so the browser's numbers
stay exact integers. Each recording's own clock is mapped onto the coordinator's with the
fit of its offset records (:mod:`importers.align`); one without them keeps its client
clock, and its view or signal says so. The frame shown at an instant is the last one taken
at or before it (:meth:`importers.frames.FrameSeries.index_at`).
"""

from __future__ import annotations

import io
import os
import threading
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from acq_common.errors import AlignmentError, ConfigError, LabelError
from acq_common.folders import find_runs
from importers.align import align_recording, fit_clock
from importers.experiment import RunInfo, run_infos
from importers.label_dictionary import LabelDictionary, load_dictionary
from importers.labels import Label, read_labels
from importers.loading import load
from importers.session import pick_files

MAX_POINTS = 2000  # points per signal sent to the page (bins of the mean beyond that)
CONTENT_TYPES = {"jpeg": "image/jpeg", "png": "image/png"}


def _mean(v: np.ndarray) -> np.ndarray:
    return np.nanmean(v.reshape(len(v), -1).astype(np.float64), axis=1)


def _sum(v: np.ndarray) -> np.ndarray:
    return np.nansum(v.reshape(len(v), -1).astype(np.float64), axis=1)


def _speed(v: np.ndarray, t_ns: np.ndarray) -> np.ndarray:
    """The speed (cm/s) of the first station that has positions."""
    pos = v.reshape(len(v), -1, v.shape[-1])[:, :, :3].astype(np.float64)
    station = next((k for k in range(pos.shape[1]) if np.isfinite(pos[:, k]).any()), 0)
    step = np.linalg.norm(np.diff(pos[:, station], axis=0), axis=1)
    dt = np.diff(t_ns).astype(np.float64) / 1e9
    with np.errstate(divide="ignore", invalid="ignore"):
        speed = np.where(dt > 0, step / dt, np.nan)
    return np.concatenate([[np.nan], speed]) if len(v) else speed


# stream -> (what the line shows, how one value is made of a sample); streams not listed are not drawn
SIGNALS: dict[str, tuple[str, Any]] = {
    "cyberglove/joints": ("glove flexion (mean of the sensors, raw)", _mean),
    "cyberglove/joints18": ("glove flexion (mean of the sensors, raw)", _mean),
    "tekscan/pressure": ("Tekscan pressure (sum, raw)", _sum),
    "rubik/taxels": ("cube pressure (sum, raw)", _sum),
    "sensing_can/taxels": ("can pressure (sum, raw)", _sum),
    "polhemus/pose": ("tracker speed (cm/s)", None),
}


def _binned(t: np.ndarray, v: np.ndarray) -> tuple[list[int], list[float | None]]:
    if len(t) > MAX_POINTS:
        edges = np.linspace(0, len(t), MAX_POINTS + 1).astype(int)
        t = np.array([t[a:b].mean() for a, b in zip(edges[:-1], edges[1:])]).astype(np.int64)
        with np.errstate(all="ignore"):
            v = np.array([np.nanmean(v[a:b]) if np.isfinite(v[a:b]).any() else np.nan
                          for a, b in zip(edges[:-1], edges[1:])])
    return [int(x) for x in t], [float(x) if np.isfinite(x) else None for x in v]


@dataclass
class View:
    """One camera stream of a run: its frames' instants on the coordinator clock, and how to serve them."""

    client: str
    stream: str
    series: Any  # importers.frames.FrameSeries
    t_ns: np.ndarray  # coordinator clock
    clock: str
    refused: str = ""
    lock: threading.Lock = field(default_factory=threading.Lock)

    def encoding(self) -> str:
        return self.series.encoded(0).encoding if len(self.series) else ""

    def index_at(self, t_ns: int) -> int:
        """The frame showing coordinator instant ``t_ns``: the last taken at or before it (-1: none yet)."""
        return int(np.searchsorted(self.t_ns, int(t_ns), side="right")) - 1

    def picture(self, i: int) -> tuple[bytes, str]:
        """Frame ``i`` as the page draws it: the recorded JPEG or PNG bytes, or an H.264 frame decoded to PNG."""
        if self.refused:
            raise LabelError(self.refused)
        with self.lock:  # one decoder state per series
            f = self.series.encoded(i)
            if f.encoding in CONTENT_TYPES:
                return bytes(f.data), CONTENT_TYPES[f.encoding]
            from PIL import Image

            buf = io.BytesIO()
            Image.fromarray(self.series.picture(i)).save(buf, format="PNG", compress_level=1)
            return buf.getvalue(), "image/png"


@dataclass
class RunView:
    """One run as the page shows it (samples and frame indexes loaded once)."""

    info: RunInfo
    t0_ns: int
    views: list[View]
    signals: list[dict[str, Any]]
    span_ns: tuple[int, int]
    problems: list[str]


def _clock_of(records, what: str) -> tuple[Any, str]:
    try:
        fit = fit_clock(records)
    except AlignmentError as exc:
        return None, f"{what}: client clock ({exc})"
    return fit, f"coordinator clock (fit of {fit.n_used} offset records)"


def _views(cameras: dict[str, str], problems: list[str]) -> list[View]:
    from importers.frames import load_frames

    out = []
    for client, path in sorted(cameras.items()):
        for name, series in load_frames(path, strict=False).items():
            fit, clock = _clock_of(series.clock, f"{client} {name}")
            t = fit.to_coordinator(series.t_ns) if fit is not None else series.t_ns
            view = View(client, name, series, np.asarray(t, np.int64), clock)
            if fit is None:
                problems.append(clock)
            if view.encoding() == "h264":
                view.refused = _h264_refusal()
            if view.refused:
                problems.append(f"{client} {name}: {view.refused}")
            out.append(view)
    return out


def _h264_refusal() -> str:
    try:
        import av  # noqa: F401  (PyAV decodes H.264: the 'video' extra)
    except ModuleNotFoundError:
        return "H.264 frames are decoded with PyAV, which is not installed: pip install 'handle-acq[video]'"
    return ""


def _signals(recordings: dict[str, str], problems: list[str]) -> list[dict[str, Any]]:
    out = []
    for client, path in sorted(recordings.items()):
        rec = align_recording(load(path, strict=False), missing="keep")
        problems += [f"{client}: {p}" for p in rec.problems]
        for name, s in sorted(rec.streams.items()):
            if name not in SIGNALS or not len(s):
                continue
            what, reduce = SIGNALS[name]
            t = np.asarray(s.t_ns, np.int64)
            v = _speed(np.asarray(s.values), t) if reduce is None else reduce(np.asarray(s.values))
            out.append({"client": client, "stream": name, "what": what, "t": t, "v": v,
                        "clock": "client clock" if rec.clock_fit is None else "coordinator clock"})
    return out


class AnnotationSession:
    """A collected session opened for annotation; runs are read when first shown."""

    def __init__(self, folder: str, dictionary: str | None = None, annotator: str = "") -> None:
        self.folder = os.path.abspath(folder)
        if not os.path.isdir(self.folder):
            raise ConfigError(f"{folder}: no such session folder")
        if not find_runs(self.folder):
            raise ConfigError(f"{folder}: not a session folder (no run-NNN folders in it)")
        self.name = os.path.basename(os.path.normpath(self.folder))
        self.dictionary: LabelDictionary = load_dictionary(dictionary)
        self.annotator = annotator
        self._runs: dict[int, RunView] = {}
        self._lock = threading.Lock()
        self.label_lock = threading.Lock()  # one label file write at a time

    def infos(self) -> dict[int, RunInfo]:
        return run_infos(self.folder)

    def runs_json(self) -> list[dict[str, Any]]:
        out = []
        for number, info in self.infos().items():
            run_dir = os.path.join(self.folder, info.dir)
            samples, cameras = _clients(run_dir) if os.path.isdir(run_dir) else ({}, {})
            duration = (info.stop_ns - info.start_ns) / 1e9 if info.start_ns and info.stop_ns else None
            out.append({"number": number, "name": info.name, "duration_s": duration, "cameras": sorted(cameras),
                        "clients": sorted(samples), "labels": len(info.labels)})
        return out

    def session_json(self) -> dict[str, Any]:
        return {"session": self.name, "annotator": self.annotator, "runs": self.runs_json(),
                "dictionary": self.dictionary.to_json()["labels"], "dictionary_source": str(self.dictionary.source)}

    def run(self, number: int) -> RunView:
        with self._lock:
            if number not in self._runs:
                self._runs[number] = self._open(number)
            return self._runs[number]

    def _open(self, number: int) -> RunView:
        info = self.infos().get(number)
        run_dir = os.path.join(self.folder, info.dir) if info else ""
        if info is None or not os.path.isdir(run_dir):
            raise LookupError(f"session {self.name} has no run {number}")
        samples, cameras = _clients(run_dir)
        problems: list[str] = []
        views = _views(cameras, problems)
        signals = _signals(samples, problems)
        firsts = [int(v.t_ns[0]) for v in views if len(v.t_ns)] + [int(s["t"][0]) for s in signals]
        lasts = [int(v.t_ns[-1]) for v in views if len(v.t_ns)] + [int(s["t"][-1]) for s in signals]
        t0 = info.start_ns if info.start_ns is not None else min(firsts, default=0)
        if info.start_ns is None:
            problems.append("no scheduled start in session.json: the time counts from the first sample, "
                            "and labels cannot be stored")
        lo = min([0, *(f - t0 for f in firsts)])
        hi = max([(info.stop_ns - t0) if info.stop_ns else 0, *(x - t0 for x in lasts)])
        return RunView(info, t0, views, signals, (lo, hi), problems)

    def run_json(self, number: int) -> dict[str, Any]:
        r = self.run(number)
        info = self.infos()[number]
        return {
            "number": number, "name": info.name, "t0_ns": str(r.t0_ns), "span": list(r.span_ns),
            "views": [{"client": v.client, "stream": v.stream, "encoding": v.encoding(), "clock": v.clock,
                       "refused": v.refused, "t": [int(x) - r.t0_ns for x in v.t_ns.tolist()]} for v in r.views],
            "signals": [{"client": s["client"], "stream": s["stream"], "what": s["what"], "clock": s["clock"],
                         **dict(zip(("t", "v"), _binned(s["t"] - r.t0_ns, s["v"])))} for s in r.signals],
            "notes": [{"t": n.t_ns - r.t0_ns, "text": n.text} for n in info.notes],
            "markers": [{"t": n.t_ns - r.t0_ns, "text": n.text} for n in info.markers],
            "labels": self.labels_json(number), "problems": r.problems,
        }

    def labels_json(self, number: int) -> list[dict[str, Any]]:
        r = self.run(number)
        return [label_json(x, r.t0_ns) for x in read_labels(self.folder, number)]


def label_json(x: Label, t0_ns: int) -> dict[str, Any]:
    return {"id": x.id, "label": x.label, "by": x.by, "start": x.start_ns - t0_ns, "end": x.end_ns - t0_ns,
            "instant": x.instant, "note": x.note, "tool": x.tool}


def _clients(run_dir: str) -> tuple[dict[str, str], dict[str, str]]:
    """A run's sample recordings and camera recordings: client id -> the file to read."""
    return pick_files(run_dir)[0], pick_files(run_dir, kind="frames")[0]
