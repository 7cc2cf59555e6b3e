"""How each stream is shown live: taxel maps as images, named values for plots.

One place for both viewers (the Foxglove bridge and the browser console), so
that a taxel map looks the same in each. Layouts come from the stream catalog;
:data:`VIEWS`, one entry per catalog stream, says how each is drawn beyond its
values by name (an image, the Foxglove layout's plots, poses in 3-D), and the
bridge, the browser console and the Foxglove layout (:mod:`.layout`) read it.

Image layouts (one pixel a taxel, 8-bit grey, 0 = no pressure, 255 = the top of
the stream's raw range):

- ``tekscan/pressure``: the 361 elements in stream order, 19 to a row (the
  order of the sensor columns, not the shape of the hand);
- ``rubik/taxels``: the six faces in catalog order, three faces to a row, each
  face its 3 x 3 taxels;
- ``sensing_can/taxels``: the can's surface unrolled, one column per panel
  (p0 left), one row per element (e0 top).
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

import numpy as np

from formats.catalog import STREAMS, StreamSpec
from formats.catalog import stream as catalog_stream

CM_PER_M = 100.0
FACES_PER_ROW = 3  # a cube's faces in the image: three to a row


@dataclass(frozen=True)
class Image:
    """An 8-bit grey image, row-major, ``width * height`` bytes."""

    width: int
    height: int
    data: bytes


def square(spec: StreamSpec, grey: np.ndarray) -> np.ndarray:
    """The values in stream order, row after row of a square just large enough (the rest 0)."""
    side = math.ceil(math.sqrt(spec.width))
    flat = np.zeros(side * side, np.uint8)
    flat[: spec.width] = grey.reshape(-1)
    return flat.reshape(side, side)


def faces(spec: StreamSpec, grey: np.ndarray) -> np.ndarray:
    """Faces (first axis) of k x k taxels (second axis) each, :data:`FACES_PER_ROW` faces to a row."""
    k = math.isqrt(spec.shape[1])
    tiles = grey.reshape(spec.shape[0], k, k)
    return np.vstack([np.hstack(list(tiles[i:i + FACES_PER_ROW])) for i in range(0, len(tiles), FACES_PER_ROW)])


def unrolled(spec: StreamSpec, grey: np.ndarray) -> np.ndarray:
    """One column per group (first axis, left to right), one row per element (second axis, top down)."""
    return grey.reshape(spec.shape).T


@dataclass(frozen=True)
class Plot:
    """A plot of the Foxglove layout: value paths under a stream's JSON topic (labelled by their last part)."""

    title: str
    paths: tuple[str, ...]


@dataclass(frozen=True)
class View:
    """How one stream is shown live besides its values by name (which every stream has).

    ``image`` lays out a sample's grey values as pixel rows; ``title`` names its
    image panel (or, with ``poses``, its 3-D panel of stations); ``plots`` are
    its plots in the Foxglove layout. ``pictures``: a frame stream (a camera's),
    shown as its live thumbnails (formats/camera/thumbnail.py), with no values.
    """

    image: Callable[[StreamSpec, np.ndarray], np.ndarray] | None = None
    title: str = ""
    plots: tuple[Plot, ...] = ()
    poses: bool = False
    pictures: bool = False


def _xyz(prefix: str) -> tuple[str, ...]:
    return tuple(f"{prefix}.{a}" for a in "xyz")


# stream -> its view, in the order of the layout's panels; every catalog stream has an entry
VIEWS: dict[str, View] = {
    "tekscan/pressure": View(square, "Tekscan Grip"),
    "cyberglove/joints": View(plots=(Plot("Glove joints (raw)", (
        "thumb_mcp", "index_mcp", "middle_mcp", "ring_mcp", "little_mcp", "wrist_flexion")),)),
    "cyberglove/joints18": View(),
    "cyberglove/status": View(),
    "polhemus/pose": View(title="Liberty stations", poses=True,
                          plots=(Plot("Liberty station 1 position (cm)", _xyz("s1")),)),
    "polhemus/counters": View(),
    "rubik/taxels": View(faces, "Cube taxels"),
    "rubik/accel": View(plots=(Plot("Cube acceleration, green face (raw)", _xyz("green")),)),
    "sensing_can/accel": View(plots=(Plot("Can acceleration, panel 0 (raw)", _xyz("p0")),)),
    "sensing_can/taxels": View(unrolled, "Can taxels",
                               plots=(Plot("Can taxels, panel 0 (raw)", tuple(f"p0.e{i}" for i in range(4))),)),
    # frame streams: one Foxglove image panel for a camera's default stream
    "camera/color": View(title="Camera", pictures=True),
    "camera/depth": View(pictures=True),
    "camera/left": View(pictures=True),
    "camera/right": View(pictures=True),
}
IMAGE_STREAMS: tuple[str, ...] = tuple(s for s, v in VIEWS.items() if v.image is not None)
PICTURE_STREAMS: tuple[str, ...] = tuple(s for s, v in VIEWS.items() if v.pictures)
# the stream whose rows are stations' poses (x, y, z, qw, qx, qy, qz), shown in 3-D
POSE_STREAM: str = next(s for s, v in VIEWS.items() if v.poses)


def image_of(stream: str, values: np.ndarray) -> Image:
    """The taxel map of one sample of an image stream."""
    spec = STREAMS[stream]
    view = VIEWS.get(stream)
    if view is None or view.image is None:
        raise KeyError(f"{stream} has no image layout")
    img = np.ascontiguousarray(view.image(spec, _grey(spec, values)))
    return Image(img.shape[1], img.shape[0], img.tobytes())


def _grey(spec: StreamSpec, values: np.ndarray) -> np.ndarray:
    lo, hi = spec.value_range
    v = np.nan_to_num(np.asarray(values, dtype=np.float64), nan=lo)
    return np.clip(np.rint((v - lo) * 255.0 / (hi - lo)), 0, 255).astype(np.uint8)


def named(stream: str, values: np.ndarray) -> dict[str, Any]:
    """A sample's values by name: flat for one axis, nested by the catalog's axis names for two.

    ``cyberglove/joints`` -> ``{"thumb_mcp": 12, ...}``; ``sensing_can/accel`` ->
    ``{"p0": {"x": .., "y": .., "z": ..}, ...}``. NaN (an inactive station) becomes None.
    """
    spec = catalog_stream(stream)
    v = np.asarray(values).reshape(spec.shape)
    if len(spec.shape) == 1:
        return {name: _num(x) for name, x in zip(spec.channels, v.tolist())}
    rows, cols = spec.axis_names
    return {r: {c: _num(x) for c, x in zip(cols, row)} for r, row in zip(rows, v.tolist())}


def _num(x: float | int) -> float | int | None:
    return None if isinstance(x, float) and math.isnan(x) else x


def json_schema(stream: str) -> dict[str, Any]:
    """The JSON schema of :func:`named` for one stream (plus ``t_ns`` and ``seq``)."""
    spec = catalog_stream(stream)
    num = {"type": ["number", "null"]}
    values: dict[str, Any]
    if len(spec.shape) == 1:
        values = {name: num for name in spec.channels}
    else:
        rows, cols = spec.axis_names
        inner = {"type": "object", "properties": {c: num for c in cols}}
        values = {r: inner for r in rows}
    return {"title": f"handle.{stream.replace('/', '.')}", "description": spec.description, "type": "object",
            "properties": {"t_ns": {"type": "integer"}, "seq": {"type": "integer"}, **values}}


def active_stations(values: np.ndarray) -> list[tuple[int, np.ndarray]]:
    """``(station number from 1, [x, y, z, qw, qx, qy, qz])`` of the stations with a pose (no NaN)."""
    v = np.asarray(values, dtype=np.float64).reshape(STREAMS[POSE_STREAM].shape)
    return [(i + 1, row) for i, row in enumerate(v) if not np.isnan(row).any()]
