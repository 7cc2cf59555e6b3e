"""Grasp primitives from Tekscan Grip frames (model π_grasp).

Steps (docs/models.md has the details):

1. cut the stream into windows of ``window_ms`` by timestamp and average each
   element over the window;
2. average the elements of each hand region (:class:`~formats.regions.RegionTable`);
3. discretise each region mean into NotActive / LowActive / HighActive;
4. per primitive and region, a 3-bin histogram of levels learned from labelled
   windows, Laplace-smoothed (``alpha`` pseudo-counts per bin);
5. posterior over primitives per window (regions independent given the
   primitive), computed in log space for all windows at once; decision by MAP.
"""

from __future__ import annotations

import csv
import json
import os
import re
from collections.abc import Mapping, Sequence
from dataclasses import dataclass

import numpy as np

from acq_common.errors import ModelError, ModelFileError, NotEnoughDataError
from formats.regions import TACTILE_STREAM, RegionTable

from .stats import log_normalise

LEVELS: tuple[str, ...] = ("NotActive", "LowActive", "HighActive")
# Upper bounds of NotActive and LowActive: [0,10], (10,190], (190,255].
THRESHOLDS: tuple[float, float] = (10.0, 190.0)
DEFAULT_WINDOW_MS = 500.0
DEFAULT_MIN_FILL = 0.5
MODEL_KIND = "handle.grasp_model"


def normalise_label(label: str) -> str:
    """``P3``, ``p3``, ``3`` and ``Primitive_3`` all name ``Primitive_3``; other labels pass through."""
    text = str(label).strip()
    m = re.fullmatch(r"(?:[Pp](?:rimitive)?_?)?([1-9]\d*)", text)
    return f"Primitive_{int(m.group(1))}" if m else text


def order_classes(labels: Sequence[str]) -> tuple[str, ...]:
    """Distinct labels, primitives in numeric order first, then the others sorted."""
    distinct = set(labels)
    prims = sorted((x for x in distinct if re.fullmatch(r"Primitive_\d+", x)), key=lambda x: int(x.split("_")[1]))
    return tuple(prims + sorted(distinct - set(prims)))


# --- windows ----------------------------------------------------------------
def window_means(
    t_ns: np.ndarray, values: np.ndarray, *, window_ms: float = DEFAULT_WINDOW_MS, min_fill: float = DEFAULT_MIN_FILL
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Average samples over consecutive windows of ``window_ms`` from the first sample.

    Returns ``(start_ns, means, counts)``: window start times (n_win,), the
    per-element means (n_win, width) and the number of samples in each
    window. Windows without samples (gaps) do not appear; windows holding
    fewer than ``min_fill`` x the median count (a cut-off last window, a
    drop-out) are dropped.
    """
    t = np.asarray(t_ns, dtype=np.int64).reshape(-1)
    vals = np.asarray(values)
    if window_ms <= 0:
        raise ModelError(f"window length must be positive, not {window_ms} ms")
    if len(t) == 0 or len(vals) == 0:
        raise NotEnoughDataError("the tactile stream has no samples")
    vals = vals.reshape(len(vals), -1)
    if len(vals) != len(t):
        raise ModelError(f"{len(t)} timestamps but {len(vals)} samples")
    if np.any(np.diff(t) < 0):
        order = np.argsort(t, kind="stable")
        t, vals = t[order], vals[order]
    width_ns = int(round(window_ms * 1e6))
    idx = (t - t[0]) // width_ns
    starts = np.flatnonzero(np.r_[True, idx[1:] != idx[:-1]])
    counts = np.diff(np.r_[starts, len(t)])
    acc = np.int64 if vals.dtype.kind in "iub" else np.float64
    sums = np.add.reduceat(vals, starts, axis=0, dtype=acc)
    means = sums / counts[:, None]
    keep = counts >= min_fill * np.median(counts)
    return t[0] + idx[starts][keep] * width_ns, means[keep], counts[keep]


@dataclass
class WindowTable:
    """One row per window: start ``t_ns``, optional ``label``, region means ``r1..rN``."""

    t_ns: np.ndarray
    means: np.ndarray
    labels: list[str] | None = None
    source: str = ""

    def __post_init__(self) -> None:
        self.t_ns = np.asarray(self.t_ns, dtype=np.int64).reshape(-1)
        self.means = np.asarray(self.means, dtype=np.float64).reshape(len(self.t_ns), -1)
        if self.labels is not None and len(self.labels) != len(self.t_ns):
            raise ModelError(f"{len(self.labels)} labels for {len(self.t_ns)} windows")

    def __len__(self) -> int:
        return len(self.t_ns)

    @property
    def columns(self) -> tuple[str, ...]:
        return tuple(f"r{i + 1}" for i in range(self.means.shape[1]))

    def levels(self, thresholds: Sequence[float] = THRESHOLDS) -> np.ndarray:
        return discretise(self.means, thresholds)

    def to_csv(self, path: str | os.PathLike) -> None:
        """Write the table (``t_ns,label,r1..rN`` or without ``label``)."""
        head = ["t_ns"] + (["label"] if self.labels is not None else []) + list(self.columns)
        with open(path, "w", newline="", encoding="utf-8") as f:
            w = csv.writer(f)
            w.writerow(head)
            for i in range(len(self)):
                row = [str(int(self.t_ns[i]))] + ([self.labels[i]] if self.labels is not None else [])
                w.writerow(row + [f"{v:.3f}" for v in self.means[i]])

    @classmethod
    def from_csv(cls, path: str | os.PathLike) -> "WindowTable":
        """Read a table written by :meth:`to_csv` (or by hand with the same columns)."""
        where = os.fspath(path)
        try:
            with open(path, newline="", encoding="utf-8") as f:
                rows = list(csv.reader(f))
        except OSError as exc:
            raise ModelFileError(f"{where}: cannot read window table: {exc.strerror}") from exc
        if not rows or "t_ns" not in rows[0]:
            raise ModelFileError(f"{where}: not a window table (first line must name t_ns and r1..rN)")
        head = [h.strip() for h in rows[0]]
        rcols = [h for h in head if re.fullmatch(r"r\d+", h)]
        if not rcols or rcols != [f"r{i + 1}" for i in range(len(rcols))]:
            raise ModelFileError(f"{where}: region columns must be r1..rN in order, found {rcols}")
        ti, ri = head.index("t_ns"), [head.index(c) for c in rcols]
        li = head.index("label") if "label" in head else None
        t, means, labels = [], [], []
        for line, row in enumerate(rows[1:], start=2):
            if not row:
                continue
            try:
                t.append(int(row[ti]))
                means.append([float(row[j]) for j in ri])
            except (ValueError, IndexError) as exc:
                raise ModelFileError(f"{where}: line {line}: bad row ({exc})") from exc
            if li is not None:
                labels.append(normalise_label(row[li]) if li < len(row) else "")
        arr = np.asarray(means, dtype=np.float64).reshape(len(t), len(rcols))
        if np.any(~np.isfinite(arr)) or np.any(arr < 0) or np.any(arr > 255):
            raise ModelFileError(f"{where}: region means must be finite and within 0..255")
        return cls(np.asarray(t, dtype=np.int64), arr, labels if li is not None else None, where)

    @classmethod
    def concat(cls, tables: Sequence["WindowTable"]) -> "WindowTable":
        if not tables:
            raise NotEnoughDataError("no window tables given")
        widths = {t.means.shape[1] for t in tables}
        if len(widths) != 1:
            raise ModelError(f"window tables have different region counts: {sorted(widths)}")
        labelled = [t.labels for t in tables if t.labels is not None]
        labels = [lab for ls in labelled for lab in ls] if len(labelled) == len(tables) else None
        return cls(
            np.concatenate([t.t_ns for t in tables]), np.concatenate([t.means for t in tables]), labels, "+".join(t.source for t in tables)
        )


def windows_from_stream(
    t_ns: np.ndarray,
    values: np.ndarray,
    *,
    regions: RegionTable | None = None,
    window_ms: float = DEFAULT_WINDOW_MS,
    label: str | None = None,
    min_fill: float = DEFAULT_MIN_FILL,
) -> WindowTable:
    """Window and region-average a tactile stream: steps 1 and 2."""
    regions = regions or RegionTable.load()
    start, means, _ = window_means(t_ns, values, window_ms=window_ms, min_fill=min_fill)
    labels = [normalise_label(label)] * len(start) if label is not None else None
    return WindowTable(start, regions.region_means(means), labels)


def windows_from_recording(recording, **options) -> WindowTable:
    """Windows of the ``tekscan/pressure`` stream of an imported :class:`formats.Recording`."""
    data = recording.streams.get(TACTILE_STREAM)
    if data is None:
        raise NotEnoughDataError(f"{recording.path}: no {TACTILE_STREAM} stream (streams: {', '.join(recording.streams) or 'none'})")
    if len(data) == 0:
        raise NotEnoughDataError(f"{recording.path}: the {TACTILE_STREAM} stream has no samples")
    table = windows_from_stream(data.t_ns, data.values, **options)
    table.source = recording.path
    return table


# --- discretisation -----------------------------------------------------------
def discretise(means: np.ndarray, thresholds: Sequence[float] = THRESHOLDS) -> np.ndarray:
    """Activation level per region: 0 NotActive (h' ≤ 10), 1 LowActive (10 < h' ≤ 190), 2 HighActive."""
    lo, hi = thresholds
    if not lo < hi:
        raise ModelError(f"thresholds must increase, got {thresholds}")
    return np.searchsorted(np.asarray([lo, hi]), np.asarray(means, dtype=np.float64), side="left").astype(np.int8)


# --- the model ------------------------------------------------------------------
PriorWeights = Mapping[str, float] | Sequence[float] | np.ndarray  # by class name, or one weight per class


def _prior_vector(classes: Sequence[str], prior: PriorWeights | None) -> np.ndarray:
    if prior is None:
        return np.full(len(classes), 1.0 / len(classes))
    if isinstance(prior, Mapping):
        named = {normalise_label(k): float(v) for k, v in prior.items()}
        unknown = set(named) - set(classes)
        if unknown:
            raise ModelError(f"prior names unknown classes: {', '.join(sorted(unknown))}")
        vec = np.array([named.get(c, 1.0) for c in classes])
    else:
        vec = np.asarray(prior, dtype=np.float64)
        if vec.shape != (len(classes),):
            raise ModelError(f"prior needs {len(classes)} values, got {vec.shape}")
    if np.any(~np.isfinite(vec)) or np.any(vec <= 0):
        raise ModelError("prior weights must be positive")
    return vec / vec.sum()


@dataclass
class GraspModel:
    """Per-primitive, per-region 3-bin histograms of activation levels, and a prior."""

    classes: tuple[str, ...]
    counts: np.ndarray  # (G, R, 3) training windows per level
    alpha: float = 1.0
    prior: PriorWeights | None = None  # normalised (G,) np.ndarray after __post_init__
    thresholds: tuple[float, float] = THRESHOLDS
    window_ms: float = DEFAULT_WINDOW_MS
    region_names: tuple[str, ...] = ()

    def __post_init__(self) -> None:
        self.counts = np.asarray(self.counts, dtype=np.float64)
        if self.counts.ndim != 3 or self.counts.shape[0] != len(self.classes) or self.counts.shape[2] != len(LEVELS):
            raise ModelError(f"counts must be (classes, regions, 3), got {self.counts.shape}")
        if self.alpha <= 0:
            raise ModelError("smoothing alpha must be positive so that no level has probability 0")
        self.prior = _prior_vector(self.classes, self.prior)

    @classmethod
    def train(
        cls,
        levels: np.ndarray,
        labels: Sequence[str],
        *,
        alpha: float = 1.0,
        prior: Mapping[str, float] | Sequence[float] | None = None,
        classes: Sequence[str] | None = None,
        **settings,
    ) -> "GraspModel":
        """Count levels per class and region from labelled windows (levels (n, R) in 0..2)."""
        lv = np.asarray(levels, dtype=np.int64)
        labs = [normalise_label(x) for x in labels]
        if lv.ndim != 2 or len(lv) == 0:
            raise NotEnoughDataError("no labelled windows to train from")
        if len(labs) != len(lv):
            raise ModelError(f"{len(labs)} labels for {len(lv)} windows")
        if "" in labs:
            raise ModelError("a training window has an empty label")
        classes = tuple(normalise_label(c) for c in classes) if classes else order_classes(labs)
        index = {c: i for i, c in enumerate(classes)}
        missing = set(labs) - set(index)
        if missing:
            raise ModelError(f"labels not among the classes: {', '.join(sorted(missing))}")
        g = np.array([index[x] for x in labs])
        n_reg = lv.shape[1]
        counts = np.zeros((len(classes), n_reg, len(LEVELS)))
        np.add.at(counts, (g[:, None], np.arange(n_reg)[None, :], lv), 1.0)
        return cls(classes, counts, alpha=alpha, prior=prior, **settings)

    @property
    def n_regions(self) -> int:
        return self.counts.shape[1]

    @property
    def likelihood(self) -> np.ndarray:
        """P(S^i = level | G): (G, R, 3), (count + alpha) / (N_G + 3 alpha)."""
        c = self.counts + self.alpha
        return c / c.sum(axis=2, keepdims=True)

    def log_likelihood(self, levels: np.ndarray) -> np.ndarray:
        """log P(s_k | G) for every window: (n, G)."""
        lv = np.asarray(levels, dtype=np.int64)
        if lv.ndim != 2 or lv.shape[1] != self.n_regions:
            raise ModelError(f"model has {self.n_regions} regions, windows have shape {lv.shape}")
        if lv.size and (lv.min() < 0 or lv.max() >= len(LEVELS)):
            raise ModelError("levels must be 0, 1 or 2")
        onehot = np.zeros((len(lv), self.n_regions * len(LEVELS)))
        onehot[np.arange(len(lv))[:, None], np.arange(self.n_regions)[None, :] * len(LEVELS) + lv] = 1.0
        return onehot @ np.log(self.likelihood).reshape(len(self.classes), -1).T

    def log_posterior(self, levels: np.ndarray) -> np.ndarray:
        """log P(G | s_k): (n, G), normalised per window."""
        assert isinstance(self.prior, np.ndarray)  # __post_init__ made it one
        return log_normalise(self.log_likelihood(levels) + np.log(self.prior)[None, :], axis=1)

    def posterior(self, levels: np.ndarray) -> np.ndarray:
        return np.exp(self.log_posterior(levels))

    def predict(self, levels: np.ndarray) -> list[str]:
        """MAP primitive of every window."""
        return [self.classes[i] for i in np.argmax(self.log_posterior(levels), axis=1)]

    def infer(self, table: WindowTable) -> tuple[np.ndarray, list[str]]:
        """Posterior (n, G) and MAP labels of a window table."""
        lp = self.log_posterior(table.levels(self.thresholds))
        return np.exp(lp), [self.classes[i] for i in np.argmax(lp, axis=1)]

    # -- files -------------------------------------------------------------------
    def to_dict(self) -> dict:
        assert isinstance(self.prior, np.ndarray)  # __post_init__ made it one
        return {
            "kind": MODEL_KIND,
            "version": 1,
            "classes": list(self.classes),
            "levels": list(LEVELS),
            "thresholds": list(self.thresholds),
            "window_ms": self.window_ms,
            "alpha": self.alpha,
            "region_names": list(self.region_names),
            "prior": self.prior.tolist(),
            "counts": self.counts.tolist(),
            "likelihood": self.likelihood.tolist(),
        }

    @classmethod
    def from_dict(cls, d: dict, where: str = "") -> "GraspModel":
        if not isinstance(d, dict) or d.get("kind") != MODEL_KIND:
            raise ModelFileError(f"{where}: not a grasp model (kind must be {MODEL_KIND!r})")
        try:
            return cls(
                tuple(d["classes"]),
                np.asarray(d["counts"], dtype=np.float64),
                alpha=float(d["alpha"]),
                prior=d.get("prior"),
                thresholds=tuple(d.get("thresholds", THRESHOLDS)),
                window_ms=float(d.get("window_ms", DEFAULT_WINDOW_MS)),
                region_names=tuple(d.get("region_names", ())),
            )
        except (KeyError, TypeError, ValueError) as exc:
            raise ModelFileError(f"{where}: malformed grasp model ({exc})") from exc

    def save(self, path: str | os.PathLike) -> None:
        with open(path, "w", encoding="utf-8") as f:
            json.dump(self.to_dict(), f, indent=1)

    @classmethod
    def load(cls, path: str | os.PathLike) -> "GraspModel":
        return cls.from_dict(read_model_json(path, "grasp model"), os.fspath(path))


def read_model_json(path: str | os.PathLike, what: str) -> dict:
    try:
        with open(path, encoding="utf-8") as f:
            return json.load(f)
    except OSError as exc:
        raise ModelFileError(f"{os.fspath(path)}: cannot read {what}: {exc.strerror}") from exc
    except json.JSONDecodeError as exc:
        raise ModelFileError(f"{os.fspath(path)}: {what} is not valid JSON ({exc.msg} at line {exc.lineno})") from exc
