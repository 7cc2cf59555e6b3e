"""Inter-annotator agreement on a session's labels: the table a dataset paper reports.

Per run and per pair of annotators (a label's ``by``):

- **Cohen's kappa on a frame grid**: the run (its scheduled start to stop on
  the coordinator clock; the labels' span when it has none) is cut into cells
  of ``grid_s`` seconds (default :data:`DEFAULT_GRID_S`, a 30 frame/s video's
  frame period); at each cell's centre each annotator's category is the
  interval label covering it (the latest-starting one when several do) or
  ``none`` (``frames_of=CLIENT``: the grid step is, per run, the median
  sample period of that client's recording, e.g. a camera's frame period).
  ``kappa = (p_o - p_e) / (1 - p_e)``; it is undefined (``None``)
  when both annotators give one same category everywhere (``p_e = 1``).
- **Per-label interval overlap**: for each label, the time both annotators
  gave it over the time either did (intersection over union of their
  intervals, in seconds of the coordinator clock).
- **Instants** (labels whose end equals their start): how many of one
  annotator's instants have an instant of the same label by the other within
  one grid cell.
"""

from __future__ import annotations

import itertools
import os
from collections.abc import Sequence
from dataclasses import asdict, dataclass, field

import numpy as np

from acq_common.errors import LabelError

from .experiment import RunInfo, run_infos
from .labels import Label

DEFAULT_GRID_S = 1 / 30
NONE = "none"


@dataclass
class PairAgreement:
    """Two annotators' agreement on one run."""

    run: int
    a: str
    b: str
    grid_s: float
    cells: int
    observed: float
    kappa: float | None
    overlap: dict[str, float] = field(default_factory=dict)  # label -> intersection over union
    instants_matched: int = 0
    instants: int = 0

    def to_json(self) -> dict:
        return asdict(self)


def _span(info: RunInfo, labels: Sequence[Label]) -> tuple[int, int]:
    start = info.start_ns if info.start_ns is not None else min(x.start_ns for x in labels)
    stop = info.stop_ns if info.stop_ns is not None else max(x.end_ns for x in labels)
    return start, max(stop, start)


def categories(labels: Sequence[Label], centres: np.ndarray) -> np.ndarray:
    """Each grid centre's interval label (the latest-starting that covers it), ``none`` elsewhere."""
    out = np.full(len(centres), NONE, dtype=object)
    for lab in sorted((x for x in labels if not x.instant), key=lambda x: x.start_ns):
        out[(centres >= lab.start_ns) & (centres < lab.end_ns)] = lab.label
    return out


def cohen_kappa(first: Sequence[str] | np.ndarray, second: Sequence[str] | np.ndarray) -> tuple[float, float | None]:
    """(observed agreement, Cohen's kappa) of two equally long category sequences; kappa None when undefined."""
    x, y = np.asarray(first, dtype=object), np.asarray(second, dtype=object)
    if len(x) != len(y) or not len(x):
        raise LabelError(f"kappa needs two equally long, non-empty sequences ({len(x)} and {len(y)})")
    observed = float(np.mean(x == y))
    expected = sum(float(np.mean(x == c)) * float(np.mean(y == c)) for c in set(x) | set(y))
    if expected >= 1.0:
        return observed, None
    return observed, (observed - expected) / (1.0 - expected)


def _merged(intervals: list[tuple[int, int]]) -> list[tuple[int, int]]:
    out: list[tuple[int, int]] = []
    for s, e in sorted(intervals):
        if out and s <= out[-1][1]:
            out[-1] = (out[-1][0], max(out[-1][1], e))
        else:
            out.append((s, e))
    return out


def _length(intervals: list[tuple[int, int]]) -> int:
    return sum(e - s for s, e in intervals)


def interval_overlap(a: Sequence[Label], b: Sequence[Label], label: str) -> float:
    """Intersection over union of the time two annotators gave ``label`` (0 when neither did)."""
    ia = _merged([(x.start_ns, x.end_ns) for x in a if x.label == label and not x.instant])
    ib = _merged([(x.start_ns, x.end_ns) for x in b if x.label == label and not x.instant])
    inter = sum(max(0, min(e1, e2) - max(s1, s2)) for s1, e1 in ia for s2, e2 in ib)
    union = _length(ia) + _length(ib) - inter
    return inter / union if union else 0.0


def _instants(a: Sequence[Label], b: Sequence[Label], tol_ns: int) -> tuple[int, int]:
    ia = [x for x in a if x.instant]
    ib = [x for x in b if x.instant]
    matched = sum(1 for x in ia if any(y.label == x.label and abs(y.start_ns - x.start_ns) <= tol_ns for y in ib))
    matched += sum(1 for y in ib if any(x.label == y.label and abs(y.start_ns - x.start_ns) <= tol_ns for x in ia))
    return matched, len(ia) + len(ib)


def pair_agreement(info: RunInfo, a: str, b: str, grid_s: float = DEFAULT_GRID_S) -> PairAgreement:
    """Agreement of annotators ``a`` and ``b`` on one run."""
    if not grid_s > 0:
        raise LabelError(f"the grid step must be positive, not {grid_s}")
    la = [x for x in info.labels if x.by == a]
    lb = [x for x in info.labels if x.by == b]
    start, stop = _span(info, la + lb)
    step = int(round(grid_s * 1e9))
    centres = np.arange(start + step // 2, max(stop, start + 1), step, dtype=np.int64)
    observed, kappa = cohen_kappa(categories(la, centres), categories(lb, centres))
    names = sorted({x.label for x in la + lb if not x.instant})
    matched, total = _instants(la, lb, step)
    return PairAgreement(info.number, a, b, grid_s, len(centres), observed, kappa,
                         {n: interval_overlap(la, lb, n) for n in names}, matched, total)


def frame_period_s(session_dir: str, run: int, client: str) -> float:
    """The median sample period of ``client``'s recording of a run (its first stream with samples)."""
    from acq_common.folders import run_dir

    from .frames import load_frames
    from .loading import load
    from .session import pick_files

    folder = os.path.join(session_dir, run_dir(run))
    files, _ = pick_files(folder, kind="all") if os.path.isdir(folder) else ({}, {})
    if client not in files:
        raise LabelError(f"{folder}: no recording of client {client!r} to take the frame grid from "
                         f"(clients: {', '.join(sorted(files)) or 'none'})")
    cameras = pick_files(folder, kind="frames")[0]
    times = ([s.t_ns for s in load_frames(files[client]).values()] if client in cameras
             else [s.t_ns for s in load(files[client]).streams.values()])
    for t_ns in times:
        steps = np.diff(np.asarray(t_ns, dtype=np.int64))
        if len(steps) and np.median(steps) > 0:
            return float(np.median(steps)) / 1e9
    raise LabelError(f"{files[client]}: no stream with two samples or more to take the frame grid from")


def session_agreement(session_dir: str, *, grid_s: float = DEFAULT_GRID_S, run: int | None = None,
                      annotators: Sequence[str] | None = None, frames_of: str | None = None) -> list[PairAgreement]:
    """Every pair of annotators on every run that two or more of them labelled; ``frames_of`` takes each
    run's grid step from that client's recording instead of ``grid_s``."""
    if not grid_s > 0:
        raise LabelError(f"the grid step must be positive, not {grid_s}")
    infos = run_infos(session_dir)
    if run is not None and run not in infos:
        raise LabelError(f"{session_dir}: no run {run} (runs: {', '.join(map(str, infos)) or 'none'})")
    rows = []
    for number, info in infos.items():
        if run is not None and number != run:
            continue
        who = sorted({x.by for x in info.labels if annotators is None or x.by in annotators})
        step = frame_period_s(session_dir, number, frames_of) if frames_of and len(who) > 1 else grid_s
        for a, b in itertools.combinations(who, 2):
            rows.append(pair_agreement(info, a, b, step))
    return rows


def format_table(rows: Sequence[PairAgreement]) -> str:
    """The agreement table as text: one line per run and pair, then each label's overlap."""
    if not rows:
        return "no run has labels by two or more annotators\n"
    out = ["Cohen's kappa on a frame grid (grid: its step); overlap = intersection over union of the labelled time",
           f"{'run':>4}  {'annotators':<24} {'grid ms':>8} {'cells':>7} {'agree':>6} {'kappa':>6}  instants  "
           "overlap per label"]
    for r in rows:
        kappa = "n/a" if r.kappa is None else f"{r.kappa:.3f}"
        per = ", ".join(f"{k} {v:.2f}" for k, v in r.overlap.items()) or "-"
        inst = f"{r.instants_matched}/{r.instants}" if r.instants else "-"
        out.append(f"{r.run:>4}  {r.a + ' / ' + r.b:<24} {r.grid_s * 1000:>8.3f} {r.cells:>7} {r.observed:>6.3f} {kappa:>6}  {inst:>8}  {per}")
    return "\n".join(out) + "\n"
