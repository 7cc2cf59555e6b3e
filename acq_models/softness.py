"""Softness of explored objects from a fingertip pad and a tracker (model π_haptic).

Steps (docs/models.md has the details):

1. pair the tactile pad and tracker samples by timestamp (tracker position
   linearly interpolated onto the tactile times) and compute per sample
   c_P = Σ h (pad intensity), c_A = (#elements with h > ``element_threshold``)
   x element area (1/6.2 cm²), and the position;
2. find the press-and-release cycles (runs of c_P > ``off_threshold`` that
   reach ``on_threshold``) and keep the press phase: contact onset to the
   c_P peak;
3. per press c_D = ``z_sign`` x (z − z0), z0 at the first contact sample,
   and least-squares fits c_P = a1 c_A^(3/2) + a2 and c_P = n1 c_D^(3/2) + n2
   with residual sums of squares Φ_A, Φ_N;
4. per material a 2-D Gaussian (maximum-likelihood mean and covariance) over
   A = (a1, a2) and over N = (n1, n2);
5. P(M | n, a) ∝ P(n|M) P(a|M) P(M), MAP; leave-one-out confusion.
"""

from __future__ import annotations

import csv
import json
import os
from collections.abc import Mapping, Sequence
from dataclasses import asdict, dataclass, fields
from typing import Any

import numpy as np

from acq_common.errors import (
    FitError,
    ModelError,
    ModelFileError,
    NoContactError,
    NotEnoughDataError,
    SingularCovarianceError,
)
from formats.regions import TACTILE_STREAM, FingertipPad

from .align_streams import overlap, resample
from .grasp import read_model_json
from .stats import confusion, gaussian_logpdf, log_normalise

TRACKER_STREAM = "polhemus/pose"
DEFAULT_STATION = 1
# Liberty's default source frame has +Z pointing down, so pressing onto a
# surface below the finger increases z: c_D = +1 x (z - z0).
DEFAULT_Z_SIGN = 1.0
ELEMENT_THRESHOLD = 0  # an element is in contact when h > this
OFF_THRESHOLD = 4.0  # c_P above this is contact (a cycle's extent)
ON_THRESHOLD = 40.0  # a cycle counts as a press when c_P reaches this
MIN_PRESS_SAMPLES = 4
POWER = 1.5
DEFAULT_RIDGE = 1e-6
MODEL_KIND = "handle.softness_model"


# --- step 1: paired samples and contact features --------------------------------
@dataclass
class ContactSeries:
    """Tactile-rate samples: time, c_P, c_A and the tracker position (cm) at each."""

    t_ns: np.ndarray
    c_P: np.ndarray
    c_A: np.ndarray
    xyz: np.ndarray  # (n, 3)

    def __len__(self) -> int:
        return len(self.t_ns)


def contact_features(pad_values: np.ndarray, element_area_cm2: float, *, element_threshold: float = ELEMENT_THRESHOLD):
    """c_P = Σ_j h^j and c_A = #(h^j > threshold) x element area, per row of ``pad_values`` (n, N)."""
    h = np.asarray(pad_values, dtype=np.float64)
    return h.sum(axis=1), (h > element_threshold).sum(axis=1) * float(element_area_cm2)


def station_positions(values: np.ndarray, station: int = DEFAULT_STATION) -> np.ndarray:
    """x, y, z (cm) of a 1-based tracker ``station`` from ``polhemus/pose`` values (n, 8, 7)."""
    vals = np.asarray(values)
    if not 1 <= station <= vals.shape[1]:
        raise ModelError(f"tracker station must be 1..{vals.shape[1]}, not {station}")
    return vals[:, station - 1, 0:3].astype(np.float64)


def pair_streams(
    tactile_t_ns: np.ndarray,
    tactile_values: np.ndarray,
    tracker_t_ns: np.ndarray,
    tracker_values: np.ndarray,
    *,
    pad: FingertipPad | None = None,
    station: int = DEFAULT_STATION,
    element_threshold: float = ELEMENT_THRESHOLD,
    method: str = "linear",
) -> ContactSeries:
    """Contact features at the tactile times where the tracker is known.

    Tracker rows that are NaN (station inactive) are left out before the
    interpolation; tactile samples outside the tracker's time span are dropped.
    """
    pad = pad or FingertipPad.load()
    xyz = station_positions(tracker_values, station)
    good = np.all(np.isfinite(xyz), axis=1)
    if not np.any(good):
        raise NotEnoughDataError(f"tracker station {station} has no valid position (inactive or not recorded)")
    tt = np.asarray(tracker_t_ns, dtype=np.int64)[good]
    t_tac = np.asarray(tactile_t_ns, dtype=np.int64)
    start, end = overlap(t_tac, tt)
    keep = (t_tac >= start) & (t_tac <= end)
    pos = resample(tt, xyz[good], t_tac[keep], method=method)
    c_p, c_a = contact_features(pad.take(np.asarray(tactile_values)[keep]), pad.element_area_cm2, element_threshold=element_threshold)
    return ContactSeries(t_tac[keep], c_p, c_a, pos)


def pair_recordings(tactile_rec, tracker_rec, **options) -> ContactSeries:
    """:func:`pair_streams` on imported recordings (``tekscan/pressure`` and ``polhemus/pose``)."""
    tac = _stream(tactile_rec, TACTILE_STREAM)
    trk = _stream(tracker_rec, TRACKER_STREAM)
    return pair_streams(tac.t_ns, tac.values, trk.t_ns, trk.values, **options)


def _stream(recording, name: str):
    data = recording.streams.get(name)
    if data is None or len(data) == 0:
        raise NotEnoughDataError(f"{recording.path}: no samples of {name}")
    return data


# --- step 2: press segments -----------------------------------------------------------
@dataclass(frozen=True)
class PressSegment:
    """Indices into a :class:`ContactSeries`: contact onset, c_P peak (press = start..peak), contact end."""

    start: int
    peak: int
    end: int

    @property
    def n_press(self) -> int:
        return self.peak - self.start + 1


def contact_cycles(c_P: np.ndarray, *, off_threshold: float = OFF_THRESHOLD, on_threshold: float = ON_THRESHOLD) -> list[tuple[int, int]]:
    """(start, end) index pairs (end exclusive) of runs with c_P > off that reach on_threshold."""
    on = np.asarray(c_P) > off_threshold
    edges = np.diff(np.r_[0, on.astype(np.int8), 0])
    starts, ends = np.flatnonzero(edges == 1), np.flatnonzero(edges == -1)
    if len(starts) == 0:
        return []
    peaks = np.maximum.reduceat(np.asarray(c_P, dtype=np.float64), starts) if len(c_P) else np.array([])
    # reduceat over [start_i, start_i+1) includes the gap after the run; gaps are <= off < on, harmless
    return [(int(s), int(e)) for s, e, p in zip(starts, ends, peaks) if p >= on_threshold]


def detect_presses(
    c_P: np.ndarray,
    *,
    off_threshold: float = OFF_THRESHOLD,
    on_threshold: float = ON_THRESHOLD,
    min_samples: int = MIN_PRESS_SAMPLES,
) -> list[PressSegment]:
    """The press phase of every press-and-release cycle with at least ``min_samples`` samples."""
    if not off_threshold < on_threshold:
        raise ModelError(f"off threshold ({off_threshold}) must be below on threshold ({on_threshold})")
    c = np.asarray(c_P, dtype=np.float64)
    out = []
    for s, e in contact_cycles(c, off_threshold=off_threshold, on_threshold=on_threshold):
        peak = s + int(np.argmax(c[s:e]))
        seg = PressSegment(s, peak, e)
        if seg.n_press >= min_samples:
            out.append(seg)
    return out


# --- step 3: per-press fits -------------------------------------------------------------
def fit_power_law(x: np.ndarray, y: np.ndarray, power: float = POWER) -> tuple[float, float, float]:
    """Least squares y = k x^power + b: returns (k, b, residual sum of squares)."""
    x = np.clip(np.asarray(x, dtype=np.float64), 0.0, None)
    y = np.asarray(y, dtype=np.float64)
    if len(x) < 3:
        raise FitError(f"a fit needs at least 3 samples, got {len(x)}")
    xp = x**power
    if np.ptp(xp) <= 1e-12 * max(1.0, float(np.max(np.abs(xp)))):
        raise FitError("all samples have the same regressor value; the slope is undetermined")
    design = np.column_stack([xp, np.ones_like(xp)])
    (k, b), *_ = np.linalg.lstsq(design, y, rcond=None)
    rss = float(np.sum((y - design @ np.array([k, b])) ** 2))
    return float(k), float(b), rss


@dataclass
class PressFit:
    """The parameters of one press, one row of the presses table."""

    material: str
    n1: float
    n2: float
    a1: float
    a2: float
    phi_N: float
    phi_A: float
    n_samples: int
    t_start_ns: int
    t_peak_ns: int
    x_cm: float
    y_cm: float
    depth_cm: float
    peak_cP: float

    @property
    def N(self) -> np.ndarray:
        return np.array([self.n1, self.n2])

    @property
    def A(self) -> np.ndarray:
        return np.array([self.a1, self.a2])


def fit_press(series: ContactSeries, seg: PressSegment, *, material: str = "", z_sign: float = DEFAULT_Z_SIGN) -> PressFit:
    """Indentation and both fits over the press phase of ``seg``."""
    sl = slice(seg.start, seg.peak + 1)
    z = series.xyz[sl, 2]
    c_d = z_sign * (z - z[0])
    c_p, c_a = series.c_P[sl], series.c_A[sl]
    n1, n2, phi_n = fit_power_law(c_d, c_p)
    a1, a2, phi_a = fit_power_law(c_a, c_p)
    x, y = series.xyz[seg.peak, 0], series.xyz[seg.peak, 1]
    return PressFit(
        material, n1, n2, a1, a2, phi_n, phi_a, seg.n_press,
        int(series.t_ns[seg.start]), int(series.t_ns[seg.peak]), float(x), float(y), float(np.max(c_d)), float(c_p.max()),
    )


def fit_presses(
    series: ContactSeries,
    *,
    material: str = "",
    z_sign: float = DEFAULT_Z_SIGN,
    off_threshold: float = OFF_THRESHOLD,
    on_threshold: float = ON_THRESHOLD,
    min_samples: int = MIN_PRESS_SAMPLES,
    skipped: list[str] | None = None,
) -> list[PressFit]:
    """Every press of a paired series, fitted.

    Cycles whose press phase is shorter than ``min_samples`` or whose fit is
    degenerate are left out, and so are presses cut by the series' ends: one
    already in contact at its first sample (no contact onset: the indentation
    and the area would count from mid-press) and one whose peak is its last
    sample; why is appended to ``skipped`` when given.
    """
    if not off_threshold < on_threshold:
        raise ModelError(f"off threshold ({off_threshold}) must be below on threshold ({on_threshold})")
    if len(series) == 0 or not np.any(series.c_P > off_threshold):
        raise NoContactError("the fingertip pad shows no contact (c_P never above the off threshold)")
    fits, notes = [], []
    for s, e in contact_cycles(series.c_P, off_threshold=off_threshold, on_threshold=on_threshold):
        seg = PressSegment(s, s + int(np.argmax(series.c_P[s:e])), e)
        when = f"press at t_ns {int(series.t_ns[s])}"
        if seg.start == 0:
            # already in contact when the paired recording begins: its onset, so z0 and the
            # area's start, are not in it (a soft press cut so fits as a hard one)
            notes.append(f"{when}: in contact from the recording's first sample (its onset is not in it)")
            continue
        if seg.end == len(series) and seg.peak == len(series) - 1:
            notes.append(f"{when}: cut before its peak by the recording's end")
            continue
        if seg.n_press < min_samples:
            notes.append(f"{when}: {seg.n_press} press samples (< {min_samples})")
            continue
        try:
            fits.append(fit_press(series, seg, material=material, z_sign=z_sign))
        except FitError as exc:
            notes.append(f"{when}: {exc}")
    if skipped is not None:
        skipped.extend(notes)
    if not fits:
        raise NotEnoughDataError(
            f"contact found but no press reaching c_P {on_threshold} with at least {min_samples} press samples and a usable fit"
            + (f" ({'; '.join(notes[:3])})" if notes else "")
        )
    return fits


PRESS_COLUMNS: tuple[str, ...] = tuple(f.name for f in fields(PressFit))


def write_presses(path: str | os.PathLike, presses: Sequence[PressFit]) -> None:
    """The presses table: ``material,n1,n2,a1,a2,phi_N,phi_A,n_samples,...``."""
    with open(path, "w", newline="", encoding="utf-8") as f:
        w = csv.DictWriter(f, fieldnames=list(PRESS_COLUMNS))
        w.writeheader()
        for p in presses:
            w.writerow({k: (repr(v) if isinstance(v, float) else v) for k, v in asdict(p).items()})


def read_presses(path: str | os.PathLike) -> list[PressFit]:
    where = os.fspath(path)
    try:
        with open(path, newline="", encoding="utf-8") as f:
            rows = list(csv.DictReader(f))
            head = rows[0].keys() if rows else []
    except OSError as exc:
        raise ModelFileError(f"{where}: cannot read presses table: {exc.strerror}") from exc
    need = {"material", "n1", "n2", "a1", "a2"}
    if rows and not need <= set(head):
        raise ModelFileError(f"{where}: presses table needs columns {', '.join(sorted(need))}")
    out = []
    types = {f.name: f.type for f in fields(PressFit)}
    for line, row in enumerate(rows, start=2):
        try:
            vals: dict[str, Any] = {}
            for k in PRESS_COLUMNS:
                raw = row.get(k)
                if raw in (None, ""):
                    raw = "0"
                vals[k] = raw if k == "material" else (int(float(raw)) if types[k] == "int" else float(raw))
        except ValueError as exc:
            raise ModelFileError(f"{where}: line {line}: bad value ({exc})") from exc
        p = PressFit(**vals)
        if not np.all(np.isfinite(np.r_[p.N, p.A])):
            raise ModelFileError(f"{where}: line {line}: non-finite parameter")
        if not p.material:
            raise ModelFileError(f"{where}: line {line}: empty material")
        out.append(p)
    if not out:
        raise NotEnoughDataError(f"{where}: presses table has no rows")
    return out


# --- steps 4-6: per-material Gaussians, posterior, leave-one-out -------------------------
def ml_gaussian(x: np.ndarray, *, ridge: float = DEFAULT_RIDGE, what: str = "") -> tuple[np.ndarray, np.ndarray]:
    """Mean and maximum-likelihood covariance (divide by n) of rows of ``x``.

    The covariance gets ``ridge`` x its own diagonal added (a relative
    regularisation that keeps the units of each parameter), which makes two
    collinear or two-sample sets invertible. A parameter with zero variance
    cannot be regularised that way and raises :class:`SingularCovarianceError`.
    """
    x = np.asarray(x, dtype=np.float64)
    if len(x) < 2:
        raise NotEnoughDataError(f"{what}: a Gaussian needs at least 2 presses, got {len(x)}")
    mu = x.mean(axis=0)
    d = x - mu
    cov = d.T @ d / len(x)
    var = np.diag(cov).copy()
    if np.any(var <= 0):
        raise SingularCovarianceError(f"{what}: a parameter has zero variance over the presses (identical values)")
    cov = cov + ridge * np.diag(var)
    if not positive_definite(cov):
        raise SingularCovarianceError(f"{what}: covariance is singular even with ridge {ridge}")
    return mu, cov


MAX_CONDITION = 1e12


def positive_definite(cov: np.ndarray) -> bool:
    """Symmetric with eigenvalues > 0 and a condition number below :data:`MAX_CONDITION`."""
    cov = np.asarray(cov, dtype=np.float64)
    if not np.all(np.isfinite(cov)) or not np.allclose(cov, cov.T):
        return False
    ev = np.linalg.eigvalsh(cov)
    return bool(ev[0] > 0 and ev[-1] / ev[0] < MAX_CONDITION)


@dataclass
class SoftnessModel:
    """Per material: Gaussians over N = (n1, n2) and A = (a1, a2), and a prior."""

    materials: tuple[str, ...]
    mu_N: np.ndarray
    sigma_N: np.ndarray
    mu_A: np.ndarray
    sigma_A: np.ndarray
    prior: np.ndarray | Sequence[float] | None = None  # normalised (M,) np.ndarray after __post_init__
    presses: tuple[int, ...] = ()
    ridge: float = DEFAULT_RIDGE

    def __post_init__(self) -> None:
        m = len(self.materials)
        self.mu_N, self.mu_A = (np.asarray(a, dtype=np.float64).reshape(m, 2) for a in (self.mu_N, self.mu_A))
        self.sigma_N, self.sigma_A = (np.asarray(a, dtype=np.float64).reshape(m, 2, 2) for a in (self.sigma_N, self.sigma_A))
        pr = np.full(m, 1.0 / m) if self.prior is None else np.asarray(self.prior, dtype=np.float64)
        if pr.shape != (m,) or np.any(pr <= 0):
            raise ModelError(f"prior needs {m} positive values")
        self.prior = pr / pr.sum()

    @classmethod
    def train(
        cls, presses: Sequence[PressFit], *, ridge: float = DEFAULT_RIDGE, prior: Mapping[str, float] | None = None
    ) -> "SoftnessModel":
        """ML Gaussians per material from fitted presses (at least 2 per material)."""
        if not presses:
            raise NotEnoughDataError("no presses to train from")
        materials = tuple(sorted({p.material for p in presses}))
        if len(materials) < 2:
            raise NotEnoughDataError(f"training needs at least 2 materials, got {list(materials)}")
        parts: dict[str, list[np.ndarray]] = {k: [] for k in ("mu_N", "sigma_N", "mu_A", "sigma_A")}
        counts = []
        for m in materials:
            rows = [p for p in presses if p.material == m]
            counts.append(len(rows))
            for key, attr in (("N", "N"), ("A", "A")):
                mu, cov = ml_gaussian(np.array([getattr(p, attr) for p in rows]), ridge=ridge, what=f"material {m!r}, {key}")
                parts[f"mu_{key}"].append(mu)
                parts[f"sigma_{key}"].append(cov)
        pr = None if prior is None else [float(prior.get(m, 1.0)) for m in materials]
        return cls(materials, **{k: np.array(v) for k, v in parts.items()}, prior=pr, presses=tuple(counts), ridge=ridge)

    def log_likelihood(self, N: np.ndarray, A: np.ndarray) -> np.ndarray:
        """log P(n|M) + log P(a|M) for rows of N and A (n, 2) -> (n, M)."""
        N, A = np.atleast_2d(N), np.atleast_2d(A)
        cols = [
            gaussian_logpdf(N, self.mu_N[k], self.sigma_N[k]) + gaussian_logpdf(A, self.mu_A[k], self.sigma_A[k])
            for k in range(len(self.materials))
        ]
        return np.column_stack(cols)

    def press_log_likelihood(self, presses: Sequence[PressFit]) -> np.ndarray:
        return self.log_likelihood(np.array([p.N for p in presses]), np.array([p.A for p in presses]))

    def log_posterior(self, N: np.ndarray, A: np.ndarray) -> np.ndarray:
        assert isinstance(self.prior, np.ndarray)  # __post_init__ made it one
        return log_normalise(self.log_likelihood(N, A) + np.log(self.prior)[None, :], axis=1)

    def classify(self, presses: Sequence[PressFit]) -> tuple[list[str], np.ndarray]:
        """MAP material and posterior (n, M) of each press."""
        post = np.exp(self.log_posterior(np.array([p.N for p in presses]), np.array([p.A for p in presses])))
        return [self.materials[i] for i in np.argmax(post, axis=1)], post

    def to_dict(self) -> dict:
        assert isinstance(self.prior, np.ndarray)  # __post_init__ made it one
        mats = [
            {
                "name": m, "presses": (self.presses[k] if self.presses else None), "prior": float(self.prior[k]),
                "mu_N": self.mu_N[k].tolist(), "sigma_N": self.sigma_N[k].tolist(),
                "mu_A": self.mu_A[k].tolist(), "sigma_A": self.sigma_A[k].tolist(),
            }
            for k, m in enumerate(self.materials)
        ]
        return {"kind": MODEL_KIND, "version": 1, "ridge": self.ridge, "features": ["N=(n1,n2)", "A=(a1,a2)"], "materials": mats}

    @classmethod
    def from_dict(cls, d: dict, where: str = "") -> "SoftnessModel":
        if not isinstance(d, dict) or d.get("kind") != MODEL_KIND:
            raise ModelFileError(f"{where}: not a softness model (kind must be {MODEL_KIND!r})")
        try:
            mats = d["materials"]

            def column(key: str) -> np.ndarray:
                return np.asarray([m[key] for m in mats], dtype=np.float64)

            model = cls(
                tuple(m["name"] for m in mats),
                column("mu_N"), column("sigma_N"), column("mu_A"), column("sigma_A"),
                prior=[m.get("prior", 1.0) for m in mats],
                presses=tuple(int(m["presses"] or 0) for m in mats),
                ridge=float(d.get("ridge", DEFAULT_RIDGE)),
            )
        except (KeyError, TypeError, ValueError) as exc:
            raise ModelFileError(f"{where}: malformed softness model ({exc})") from exc
        for k in range(len(model.materials)):
            for s in (model.sigma_N[k], model.sigma_A[k]):
                if not positive_definite(s):
                    raise SingularCovarianceError(f"{where}: covariance of {model.materials[k]!r} is not positive definite")
        return model

    def save(self, path: str | os.PathLike) -> None:
        with open(path, "w", encoding="utf-8") as f:
            json.dump(self.to_dict(), f, indent=1)

    @classmethod
    def load(cls, path: str | os.PathLike) -> "SoftnessModel":
        return cls.from_dict(read_model_json(path, "softness model"), os.fspath(path))


def leave_one_out(presses: Sequence[PressFit], *, ridge: float = DEFAULT_RIDGE) -> tuple[tuple[str, ...], list[str], list[str], np.ndarray]:
    """Train on all presses but one, classify that one, for every press.

    Returns ``(materials, true, predicted, confusion)`` with confusion rows =
    true material. Every material needs at least 3 presses (2 remain to train).
    """
    materials = tuple(sorted({p.material for p in presses}))
    for m in materials:
        n = sum(p.material == m for p in presses)
        if n < 3:
            raise NotEnoughDataError(f"leave-one-out needs at least 3 presses per material; {m!r} has {n}")
    true, pred = [], []
    for i, p in enumerate(presses):
        model = SoftnessModel.train([q for j, q in enumerate(presses) if j != i], ridge=ridge)
        true.append(p.material)
        pred.append(model.classify([p])[0][0])
    return materials, true, pred, confusion(true, pred, materials)
