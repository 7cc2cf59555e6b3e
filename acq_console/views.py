"""How each stream is shown live: taxel maps as images, named values for plots.

One place for both viewers (the Foxglove bridge and the browser console), so
that a taxel map looks the same in each. Layouts come from the stream catalog.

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
from dataclasses import dataclass
from typing import Any

import numpy as np

from formats.catalog import RUBIK_TAXELS_PER_FACE, STREAMS, StreamSpec, stream as catalog_stream

IMAGE_STREAMS = ("tekscan/pressure", "rubik/taxels", "sensing_can/taxels")
POSE_STREAM = "polhemus/pose"
CM_PER_M = 100.0


@dataclass(frozen=True)
class Image:
    """An 8-bit grey image, row-major, ``width * height`` bytes."""

    width: int
    height: int
    data: bytes


def image_of(stream: str, values: np.ndarray) -> Image:
    """The taxel map of one sample of an image stream."""
    spec = STREAMS[stream]
    grey = _grey(spec, values)
    if stream == "tekscan/pressure":
        side = math.ceil(math.sqrt(spec.width))
        flat = np.zeros(side * side, np.uint8)
        flat[: spec.width] = grey.reshape(-1)
        return Image(side, side, flat.tobytes())
    if stream == "rubik/taxels":
        k = int(math.isqrt(RUBIK_TAXELS_PER_FACE))
        faces = grey.reshape(spec.shape[0], k, k)
        rows = [np.hstack(list(faces[i:i + 3])) for i in range(0, len(faces), 3)]
        img = np.vstack(rows)
        return Image(img.shape[1], img.shape[0], np.ascontiguousarray(img).tobytes())
    if stream == "sensing_can/taxels":
        img = np.ascontiguousarray(grey.reshape(spec.shape).T)  # rows = elements, columns = panels
        return Image(img.shape[1], img.shape[0], img.tobytes())
    raise KeyError(f"{stream} has no image layout")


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
