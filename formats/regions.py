"""Tables that map Tekscan elements to hand regions and to the fingertip pad.

Both tables are JSON files shipped as package data (``formats/data``); a lab
with another glove map passes its own file. Layouts come from the stream
catalog (``tekscan/pressure``), never from here.
"""

from __future__ import annotations

import json
import os
from dataclasses import dataclass
from importlib import resources

import numpy as np

from acq_common.errors import ModelFileError
from formats.catalog import stream

TACTILE_STREAM = "tekscan/pressure"
DEFAULT_REGIONS = "grasp_regions.json"
DEFAULT_PAD = "fingertip_pad.json"


def read_json(path: str | os.PathLike | None, default: str, kind: str) -> tuple[dict, str]:
    try:
        if path is None:
            text = resources.files("formats").joinpath("data", default).read_text()
            where = f"formats/data/{default}"
        else:
            with open(path, encoding="utf-8") as f:
                text = f.read()
            where = os.fspath(path)
        doc = json.loads(text)
    except OSError as exc:
        raise ModelFileError(f"{path}: cannot read {kind} table: {exc.strerror}") from exc
    except json.JSONDecodeError as exc:
        raise ModelFileError(f"{where}: not valid JSON ({exc.msg} at line {exc.lineno})") from exc
    if not isinstance(doc, dict) or doc.get("kind") != f"handle.{kind}":
        raise ModelFileError(f"{where}: not a {kind} table (kind must be 'handle.{kind}')")
    return doc, where


def _check_elements(elements: np.ndarray, where: str, width: int) -> None:
    if elements.size and (elements.min() < 0 or elements.max() >= width):
        raise ModelFileError(f"{where}: element index out of range 0..{width - 1}")
    if len(np.unique(elements)) != elements.size:
        raise ModelFileError(f"{where}: an element is listed twice")


@dataclass(frozen=True)
class RegionTable:
    """Element -> region assignment. ``region_of[e]`` is the 0-based region of element ``e`` or -1."""

    names: tuple[str, ...]
    region_of: np.ndarray
    source: str = ""

    @classmethod
    def load(cls, path: str | os.PathLike | None = None) -> "RegionTable":
        """Read a region table (default: the shipped 15-region table)."""
        doc, where = read_json(path, DEFAULT_REGIONS, "grasp_regions")
        width = stream(doc.get("stream", TACTILE_STREAM)).width
        try:
            regions = sorted(doc["regions"], key=lambda r: int(r["id"]))
            names = tuple(str(r["name"]) for r in regions)
            lists = [np.asarray(r["elements"], dtype=np.int64) for r in regions]
        except (KeyError, TypeError, ValueError) as exc:
            raise ModelFileError(f"{where}: malformed region entry ({exc})") from exc
        if not regions:
            raise ModelFileError(f"{where}: no regions")
        _check_elements(np.concatenate(lists), where, width)
        region_of = np.full(width, -1, dtype=np.int64)
        for i, els in enumerate(lists):
            if els.size == 0:
                raise ModelFileError(f"{where}: region {names[i]!r} has no elements")
            region_of[els] = i
        return cls(names, region_of, where)

    @property
    def n_regions(self) -> int:
        return len(self.names)

    @property
    def columns(self) -> tuple[str, ...]:
        """Column names of region means in tables: ``r1`` .. ``rN``."""
        return tuple(f"r{i + 1}" for i in range(self.n_regions))

    def sizes(self) -> np.ndarray:
        return np.bincount(self.region_of[self.region_of >= 0], minlength=self.n_regions)

    def averaging_matrix(self) -> np.ndarray:
        """(n_elements, n_regions) matrix W with ``means = values @ W`` the per-region means."""
        w = np.zeros((len(self.region_of), self.n_regions))
        used = np.flatnonzero(self.region_of >= 0)
        w[used, self.region_of[used]] = 1.0
        return w / self.sizes()[None, :]

    def region_means(self, element_values: np.ndarray) -> np.ndarray:
        """Mean of each region for every row of ``element_values`` (n, n_elements) -> (n, n_regions)."""
        vals = np.asarray(element_values, dtype=np.float64)
        if vals.ndim != 2 or vals.shape[1] != len(self.region_of):
            raise ModelFileError(
                f"region table {self.source} covers {len(self.region_of)} elements, values have shape {vals.shape}"
            )
        return vals @ self.averaging_matrix()


@dataclass(frozen=True)
class FingertipPad:
    """The rows x cols fingertip pad: element indices in ``elements`` (rows, cols)."""

    elements: np.ndarray
    elements_per_cm2: float
    source: str = ""

    @classmethod
    def load(cls, path: str | os.PathLike | None = None) -> "FingertipPad":
        """Read a pad table (default: the shipped 4 x 4 index-fingertip pad)."""
        doc, where = read_json(path, DEFAULT_PAD, "fingertip_pad")
        width = stream(doc.get("stream", TACTILE_STREAM)).width
        try:
            els = np.asarray(doc["elements"], dtype=np.int64)
            density = float(doc.get("elements_per_cm2", 6.2))
        except (KeyError, TypeError, ValueError) as exc:
            raise ModelFileError(f"{where}: malformed pad table ({exc})") from exc
        if els.ndim != 2 or els.size == 0:
            raise ModelFileError(f"{where}: 'elements' must be a non-empty list of rows")
        if density <= 0:
            raise ModelFileError(f"{where}: elements_per_cm2 must be positive")
        _check_elements(els.ravel(), where, width)
        return cls(els, density, where)

    @property
    def element_area_cm2(self) -> float:
        """Area of one element: 1 / density (6.2 elements per cm² -> 0.1613 cm²)."""
        return 1.0 / self.elements_per_cm2

    @property
    def pitch_cm(self) -> float:
        """Centre-to-centre distance of square elements of that area."""
        return float(np.sqrt(self.element_area_cm2))

    @property
    def size(self) -> int:
        return int(self.elements.size)

    def take(self, tactile_values: np.ndarray) -> np.ndarray:
        """The pad's elements of tactile frames (n, n_elements) -> (n, size), row by row."""
        return np.asarray(tactile_values)[:, self.elements.ravel()]


PRIMITIVES: tuple[str, ...] = tuple(f"Primitive_{i}" for i in range(1, 8))
NO_CONTACT = "Primitive_7"
# What each primitive is, in the words a lab uses (the simulated patterns of
# acq_synthetic.scenarios follow these): for messages and plots, never for files.
PRIMITIVE_NAMES: dict[str, str] = {
    "Primitive_1": "pinch", "Primitive_2": "tripod", "Primitive_3": "power", "Primitive_4": "lateral",
    "Primitive_5": "cylindrical", "Primitive_6": "hook", NO_CONTACT: "no contact",
}


def display_name(label: str) -> str:
    """``Primitive_1`` -> ``pinch``; a label of another vocabulary is returned as it is."""
    return PRIMITIVE_NAMES.get(label, label)


def time_shares(labels, order=PRIMITIVES) -> str:
    """``pinch 14 %, no contact 30 %``: how much of the time each label holds (windows are of
    equal length), in ``order`` and then any other labels, largest first among those."""
    labels = list(labels)
    if not labels:
        return "nothing"
    counts = {lab: labels.count(lab) for lab in dict.fromkeys(labels)}
    ranked = [lab for lab in order if lab in counts] + sorted(set(counts) - set(order), key=lambda k: -counts[k])
    return ", ".join(f"{display_name(lab)} {100 * counts[lab] / len(labels):.0f} %" for lab in ranked)
