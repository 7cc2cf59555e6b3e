"""The simulated world of the active-exploration experiments (thesis ch. 7).

A tabletop workspace of square cells, each of one material; a simulated
fingertip probing a cell returns a texture number E and a compliance number
C drawn for the cell's true material. Everything the thesis prints is used
as printed; what it does not print is a labelled stand-in:

- the per-material feature means and stds (:data:`MATERIAL_FEATURES`) were
  fitted so that the thesis's perception test reproduces its Tables 7.3 and
  7.4; they have no physical meaning;
- the layout (wood with a silicone rectangle and a plush triangle) is the
  default layout file ``acq_synthetic/data/exploration_layout.json``; any lab
  passes its own file.

This module is the one place these materials and numbers are declared: the
exploration models import them from here.
"""

from __future__ import annotations

import json
import os
from collections.abc import Sequence
from dataclasses import dataclass
from importlib import resources

import numpy as np

from acq_common.errors import HandleError

LAYOUT_KIND = "handle.exploration_layout"
DEFAULT_LAYOUT = "exploration_layout.json"
DEFAULT_NOISE_FRAC = 0.5  # Q ~ N(0, noise_frac * mu(m)) added to E and C (thesis: mu/2)
DEFAULT_START_SEED = 2017

# Material_1..10 of the thesis (Xu et al. 2013), in its order.
MATERIALS: tuple[str, ...] = (
    "acrylic", "brick", "copper", "damp_sponge", "feather",
    "rough_foam", "plush_toy", "silicone", "soft_foam", "wood",
)

# Stand-in (mu_E, sd_E, mu_C, sd_C) per material: fitted, not measured (see the docstring).
MATERIAL_FEATURES: dict[str, tuple[float, float, float, float]] = {
    "acrylic": (124.7, 32.0, 1.139, 0.745),
    "brick": (557.6, 88.9, 3.725, 0.342),
    "copper": (213.5, 40.6, 1.396, 0.642),
    "damp_sponge": (72.65, 21.4, 29.51, 5.22),
    "feather": (1.935, 0.971, 12.57, 9.99),
    "rough_foam": (1000.0, 40.6, 12.13, 2.24),
    "plush_toy": (87.67, 22.6, 1000.0, 30.4),
    "silicone": (688.2, 34.6, 335.0, 33.6),
    "soft_foam": (194.7, 53.5, 0.3864, 0.342),
    "wood": (696.8, 280.0, 2.918, 0.256),
}


class WorldError(HandleError, ValueError):
    """A layout file or world parameter that cannot be used."""


def feature_table(materials: Sequence[str] = MATERIALS) -> np.ndarray:
    """(M, 4) array of (mu_E, sd_E, mu_C, sd_C) rows for ``materials``."""
    missing = [m for m in materials if m not in MATERIAL_FEATURES]
    if missing:
        raise WorldError(f"no texture/compliance features for material(s) {', '.join(missing)}; known: {', '.join(MATERIALS)}")
    return np.array([MATERIAL_FEATURES[m] for m in materials], dtype=np.float64)


@dataclass(frozen=True)
class Sensor:
    """The simulated fingertip: E ~ N(mu_E, sd_E) + Q_E, C ~ N(mu_C, sd_C) + Q_C, Q ~ N(0, noise_frac * mu)."""

    features: np.ndarray  # (M, 4) as :func:`feature_table`
    noise_frac: float = DEFAULT_NOISE_FRAC

    def __post_init__(self) -> None:
        if self.noise_frac < 0:
            raise WorldError(f"sensor noise fraction must be >= 0, not {self.noise_frac}")

    def sample(self, material: int, rng: np.random.Generator, n: int = 1) -> np.ndarray:
        """(n, 2) draws of (E, C) for material index ``material``."""
        mu_e, sd_e, mu_c, sd_c = self.features[material]
        mu = np.array([mu_e, mu_c])
        sd = np.array([sd_e, sd_c])
        return mu + sd * rng.standard_normal((n, 2)) + self.noise_frac * mu * rng.standard_normal((n, 2))


def outline_points(polygon: np.ndarray, n: int) -> np.ndarray:
    """``n`` points evenly spaced along a closed polygon's perimeter, from its first vertex."""
    p = np.asarray(polygon, dtype=np.float64)
    seg = np.roll(p, -1, axis=0) - p
    lengths = np.hypot(seg[:, 0], seg[:, 1])
    cum = np.r_[0.0, np.cumsum(lengths)]
    s = np.arange(n) * cum[-1] / n
    k = np.searchsorted(cum, s, side="right") - 1
    frac = (s - cum[k]) / lengths[k]
    return p[k] + frac[:, None] * seg[k]


def inside_polygon(x: np.ndarray, y: np.ndarray, polygon: np.ndarray) -> np.ndarray:
    """Even-odd test of points (x, y) against a polygon; points on an edge count as inside."""
    p = np.asarray(polygon, dtype=np.float64)
    x = np.asarray(x, dtype=np.float64)
    y = np.asarray(y, dtype=np.float64)
    inside = np.zeros(x.shape, bool)
    edge = np.zeros(x.shape, bool)
    for (x1, y1), (x2, y2) in zip(p, np.roll(p, -1, axis=0)):
        cross = (x2 - x1) * (y - y1) - (y2 - y1) * (x - x1)
        within = (np.minimum(x1, x2) - 1e-9 <= x) & (x <= np.maximum(x1, x2) + 1e-9) & (np.minimum(y1, y2) - 1e-9 <= y) & (y <= np.maximum(y1, y2) + 1e-9)
        edge |= (np.abs(cross) < 1e-9) & within
        if y1 != y2:
            crosses = ((y1 > y) != (y2 > y)) & (x < x1 + (y - y1) * (x2 - x1) / (y2 - y1))
            inside ^= crosses
    return inside | edge


@dataclass(frozen=True)
class Layout:
    """A workspace: materials per cell, the shape templates and the tasks (task -> target material)."""

    materials: tuple[str, ...]
    cell_cm: float
    truth: np.ndarray  # (ny, nx) material index per cell
    templates: dict[str, np.ndarray]  # name -> (n, 2) outline points centred on the origin, cm
    tasks: dict[str, str]  # task name -> material whose borders it follows
    source: str = ""

    @property
    def shape(self) -> tuple[int, int]:
        return self.truth.shape

    @property
    def n_cells(self) -> int:
        return int(self.truth.size)

    @property
    def diagonal_cm(self) -> float:
        ny, nx = self.shape
        return float(np.hypot(nx * self.cell_cm, ny * self.cell_cm))

    def centres(self) -> np.ndarray:
        """(ny*nx, 2) cell centres (x, y) in cm, row-major (iy, ix)."""
        ny, nx = self.shape
        iy, ix = np.divmod(np.arange(ny * nx), nx)
        return np.column_stack([(ix + 0.5) * self.cell_cm, (iy + 0.5) * self.cell_cm])

    def material_index(self, name: str) -> int:
        if name not in self.materials:
            raise WorldError(f"material {name!r} is not in the layout's materials ({', '.join(self.materials)})")
        return self.materials.index(name)

    def task_material(self, task: str) -> int:
        """Material index of ``task``'s target material."""
        if task not in self.tasks:
            raise WorldError(f"unknown task {task!r}; this layout has {', '.join(self.tasks)}")
        return self.material_index(self.tasks[task])

    def border_cells(self, material: int) -> np.ndarray:
        """(ny, nx) mask: cells of ``material`` with a 4-neighbour of another material (the workspace edge does not count)."""
        t = self.truth
        own = t == material
        other = np.zeros_like(own)
        other[1:, :] |= t[:-1, :] != material
        other[:-1, :] |= t[1:, :] != material
        other[:, 1:] |= t[:, :-1] != material
        other[:, :-1] |= t[:, 1:] != material
        return own & other

    def start_cells(self, runs: int, seed: int = DEFAULT_START_SEED) -> np.ndarray:
        """Flat indices of the start cells of runs 0..runs-1 (shared by every task and configuration)."""
        return np.random.default_rng(seed).integers(0, self.n_cells, runs)


def _need(doc: dict, key: str, kind: type | tuple[type, ...], where: str):
    value = doc.get(key)
    if not isinstance(value, kind):
        what = kind.__name__ if isinstance(kind, type) else " or ".join(k.__name__ for k in kind)
        raise WorldError(f"{where}: '{key}' missing or not a {what}")
    return value


def _polygon(item: dict, where: str) -> np.ndarray:
    poly = np.asarray(item.get("polygon_cm", ()), dtype=np.float64)
    if poly.ndim != 2 or poly.shape[1] != 2 or len(poly) < 3:
        raise WorldError(f"{where}: 'polygon_cm' must be a list of at least 3 [x, y] points")
    return poly


def layout_from_dict(doc: dict, where: str = "layout") -> Layout:
    """Build a :class:`Layout` from the JSON document of a layout file."""
    if not isinstance(doc, dict) or doc.get("kind") != LAYOUT_KIND:
        raise WorldError(f"{where}: not an exploration layout (kind must be {LAYOUT_KIND!r})")
    materials = tuple(_need(doc, "materials", list, where))
    try:
        feature_table(materials)
    except WorldError as exc:
        raise WorldError(f"{where}: {exc}") from exc
    cell = float(_need(doc, "cell_cm", (int, float), where))
    size = _need(doc, "size_cm", list, where)
    if cell <= 0 or len(size) != 2 or min(size) <= 0:
        raise WorldError(f"{where}: 'cell_cm' and both 'size_cm' [x, y] must be positive")
    nx, ny = int(round(size[0] / cell)), int(round(size[1] / cell))
    if not np.isclose(nx * cell, size[0]) or not np.isclose(ny * cell, size[1]):
        raise WorldError(f"{where}: size_cm {size} is not a whole number of {cell:g} cm cells")
    bg = _need(doc, "background", str, where)
    if bg not in materials:
        raise WorldError(f"{where}: background {bg!r} is not one of the materials")
    truth = np.full((ny, nx), materials.index(bg), np.int64)
    iy, ix = np.mgrid[0:ny, 0:nx]
    cx, cy = (ix + 0.5) * cell, (iy + 0.5) * cell
    for k, region in enumerate(_need(doc, "regions", list, where)):
        name = region.get("material") if isinstance(region, dict) else None
        if name not in materials:
            raise WorldError(f"{where}: region {k} names material {name!r}, not one of the materials")
        mask = inside_polygon(cx, cy, _polygon(region, f"{where}: region {k}"))
        if not mask.any():
            raise WorldError(f"{where}: region {k} ({name}) contains no cell centre")
        truth[mask] = materials.index(name)
    templates = {}
    for k, tpl in enumerate(_need(doc, "templates", list, where)):
        n = tpl.get("points", 50)
        if not isinstance(n, int) or n < 3 or not isinstance(tpl.get("name"), str):
            raise WorldError(f"{where}: template {k} needs a 'name' and 'points' >= 3")
        pts = outline_points(_polygon(tpl, f"{where}: template {k}"), n)
        templates[tpl["name"]] = pts - pts.mean(axis=0)
    tasks = _need(doc, "tasks", dict, where)
    for task, mat in tasks.items():
        if mat not in materials:
            raise WorldError(f"{where}: task {task} follows {mat!r}, not one of the materials")
        if not (truth == materials.index(mat)).any():
            raise WorldError(f"{where}: task {task}'s material {mat} covers no cell")
    return Layout(materials, cell, truth, templates, dict(tasks), where)


def load_layout(path: str | os.PathLike | None = None) -> Layout:
    """A layout file (JSON, kind ``handle.exploration_layout``); ``None`` is the shipped stand-in."""
    try:
        if path is None:
            where = f"acq_synthetic/data/{DEFAULT_LAYOUT}"
            text = resources.files("acq_synthetic").joinpath("data", DEFAULT_LAYOUT).read_text()
        else:
            where = os.fspath(path)
            with open(path, encoding="utf-8") as f:
                text = f.read()
        doc = json.loads(text)
    except OSError as exc:
        raise WorldError(f"{path}: cannot read the layout: {exc.strerror}") from exc
    except json.JSONDecodeError as exc:
        raise WorldError(f"{where}: not valid JSON ({exc.msg} at line {exc.lineno})") from exc
    return layout_from_dict(doc, where)
