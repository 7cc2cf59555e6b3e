"""ROS 2 message layouts (``ros2msg`` schema + CDR payload) for every catalog stream.

Each stream maps to one message type whose CDR encoding has the same length
and the same byte positions for every message of the stream: arrays have a
fixed length (or a sequence whose length never changes), and strings are
constants. That makes a run of messages a numpy structured array, so whole
chunks are encoded and decoded without per-message Python code.

Well-known types are used where Foxglove can display them:

- ``tekscan/pressure`` -> ``sensor_msgs/msg/Image`` 19x19 ``mono8`` (the 361
  elements in catalog order, 19 per row);
- ``rubik/taxels`` -> ``sensor_msgs/msg/Image`` 6x9 ``mono16`` (row = face);
- ``sensing_can/taxels`` -> ``sensor_msgs/msg/Image`` 10x4 ``mono8`` (row = panel);
- ``polhemus/pose`` -> ``geometry_msgs/msg/PoseArray``, one pose per station,
  metres and ``(x, y, z, w)`` quaternions as ROS wants them (the catalog keeps
  centimetres and ``w`` first; the conversion is exact for float32 values).

The others use ``handle_msgs/msg/*`` types with fixed-size arrays. A stream's
layout is its entry in :data:`NAMED_LAYOUTS` (the well-known types above, and
the names and comments of the ``handle_msgs`` types already in files), else
derived from the catalog by :func:`derived_layout`: so a new stream needs no
entry here unless it wants a well-known type.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from dataclasses import dataclass, field

import numpy as np
import numpy.typing as npt

from formats.catalog import STREAMS, StreamSpec, stream

CDR_LE_HEADER = b"\x00\x01\x00\x00"  # CDR, little endian, no options
SEPARATOR = "=" * 80

TIME_DEF = "int32 sec\nuint32 nanosec\n"
HEADER_DEF = (
    "# Standard metadata for higher-level stamped data types.\n"
    "builtin_interfaces/Time stamp\n"
    "string frame_id\n"
)
POSE_DEFS = {
    "geometry_msgs/Pose": "Point position\nQuaternion orientation\n",
    "geometry_msgs/Point": "float64 x\nfloat64 y\nfloat64 z\n",
    "geometry_msgs/Quaternion": "float64 x 0\nfloat64 y 0\nfloat64 z 0\nfloat64 w 1\n",
}

_ROS_TYPES = {
    np.dtype(np.uint8): "uint8",
    np.dtype(np.uint16): "uint16",
    np.dtype(np.uint32): "uint32",
    np.dtype(np.int32): "int32",
    np.dtype(np.float32): "float32",
    np.dtype(np.float64): "float64",
}


@dataclass
class DataField:
    """A payload field filled from catalog values.

    ``src`` are indices into the flattened catalog sample, one per element of
    the field (row-major over ``shape``); ``scale`` multiplies catalog values
    on the way in (None: stored as they are).
    """

    name: str
    dtype: np.dtype
    shape: tuple[int, ...]
    offset: int
    src: np.ndarray
    scale: np.ndarray | None = None

    identity: bool = field(init=False)

    def __post_init__(self) -> None:
        # The field is the whole sample in catalog order: copy without index arrays.
        self.identity = self.scale is None and bool(np.array_equal(self.src, np.arange(len(self.src))))


@dataclass
class CdrLayout:
    """Fixed CDR layout of one stream's messages.

    ``dtype`` is a structured dtype over one payload (``itemsize`` = payload
    length) with fields ``sec``, ``nanosec`` and the data fields at their CDR
    byte offsets; ``template`` holds the constant bytes (encapsulation header,
    strings, sizes).
    """

    stream: StreamSpec
    schema_name: str
    schema_text: str
    template: bytes
    dtype: np.dtype
    stamp_offset: int
    fields: list[DataField] = field(default_factory=list)
    units: str = ""  # the units of the message's values, where they differ from the catalog's

    @property
    def message_units(self) -> str:
        """Units of the values as the ROS 2 message carries them (what Foxglove shows)."""
        return self.units or self.stream.units

    @property
    def size(self) -> int:
        return len(self.template)

    def field_offsets(self, base: int) -> dict[str, tuple[np.dtype, int]]:
        """Field name -> (dtype, offset) with the payload starting at ``base``."""
        out: dict[str, tuple[np.dtype, int]] = {
            "sec": (np.dtype("<i4"), base + self.stamp_offset),
            "nanosec": (np.dtype("<u4"), base + self.stamp_offset + 4),
        }
        for f in self.fields:
            out[f.name] = (np.dtype((f.dtype.newbyteorder("<"), f.shape)), base + f.offset)
        return out

    def fill(self, rec: np.ndarray, values: np.ndarray) -> None:
        """Write the data fields of ``rec`` (structured, any base) from catalog values."""
        flat = values.reshape(len(values), -1)
        for f in self.fields:
            target = rec[f.name].reshape(len(rec), -1)
            if f.identity:
                target[...] = flat
            else:
                src = flat[:, f.src].astype(np.float64 if f.scale is not None else f.dtype)
                target[...] = src * f.scale if f.scale is not None else src

    def extract(self, rec: np.ndarray, out: np.ndarray | None = None) -> np.ndarray:
        """Catalog values (n, *shape) from the data fields of ``rec`` (into ``out`` when given)."""
        spec = self.stream
        n = len(rec)
        if out is None:
            out = np.empty((n, *spec.shape), dtype=spec.dtype)
        flat = out.reshape(n, spec.width)
        for f in self.fields:
            src = rec[f.name].reshape(n, -1)
            if f.identity:
                flat[...] = src
            elif f.scale is not None:
                flat[:, f.src] = src / f.scale
            else:
                flat[:, f.src] = src
        return out

class _Builder:
    """Lays out CDR fields with their alignment (relative to the end of the encapsulation header)."""

    def __init__(self) -> None:
        self.buf = bytearray(CDR_LE_HEADER)
        self.fields: list[DataField] = []
        self.stamp_offset = -1

    def align(self, size: int) -> None:
        pad = (-(len(self.buf) - 4)) % size
        self.buf += b"\x00" * pad

    def scalar(self, dtype: str, value: int | float = 0) -> int:
        dt = np.dtype(dtype)
        self.align(dt.itemsize)
        off = len(self.buf)
        self.buf += np.array(value, dtype=dt).tobytes()
        return off

    def string(self, text: str) -> None:
        raw = text.encode() + b"\x00"
        self.scalar("<u4", len(raw))
        self.buf += raw

    def header(self, frame_id: str) -> None:
        self.stamp_offset = self.scalar("<i4")
        self.scalar("<u4")
        self.string(frame_id)

    def data(self, name: str, dtype: np.dtype, shape: tuple[int, ...], src, scale=None, *, sequence: bool) -> None:
        dtype = np.dtype(dtype)
        count = int(np.prod(shape))
        if sequence:
            self.scalar("<u4", shape[0])
        self.align(dtype.itemsize)
        off = len(self.buf)
        self.buf += b"\x00" * (count * dtype.itemsize)
        scale_arr = None if scale is None else np.asarray(scale, dtype=np.float64)
        self.fields.append(DataField(name, dtype, shape, off, np.asarray(src, dtype=np.intp), scale_arr))

    def layout(self, spec: StreamSpec, schema_name: str, schema_text: str, units: str = "") -> CdrLayout:
        names = ["sec", "nanosec"] + [f.name for f in self.fields]
        formats = [np.dtype("<i4"), np.dtype("<u4")] + [np.dtype((f.dtype.newbyteorder("<"), f.shape)) for f in self.fields]
        offsets = [self.stamp_offset, self.stamp_offset + 4] + [f.offset for f in self.fields]
        dtype = np.dtype({"names": names, "formats": formats, "offsets": offsets, "itemsize": len(self.buf)})
        return CdrLayout(spec, schema_name, schema_text, bytes(self.buf), dtype, self.stamp_offset, self.fields, units)


def _schema(main: str, deps: dict[str, str]) -> str:
    parts = [main]
    for name, text in deps.items():
        parts.append(f"{SEPARATOR}\nMSG: {name}\n{text}")
    return "\n".join(parts)


def _header_deps() -> dict[str, str]:
    return {"std_msgs/Header": HEADER_DEF, "builtin_interfaces/Time": TIME_DEF}


def frame_id(spec: StreamSpec) -> str:
    return spec.name.replace("/", "_")


IMAGE_MAIN = (
    "std_msgs/Header header\n"
    "uint32 height\nuint32 width\nstring encoding\nuint8 is_bigendian\nuint32 step\nuint8[] data\n"
)


def image_layout(spec: StreamSpec, height: int, width: int) -> CdrLayout:
    """``sensor_msgs/msg/Image`` of ``height`` x ``width`` mono8/mono16 pixels, row-major over the catalog sample."""
    if height * width != spec.width:
        raise ValueError(f"{spec.name}: {height}x{width} image for {spec.width} values")
    item = spec.dtype.itemsize
    encoding = {1: "mono8", 2: "mono16"}[item]
    b = _Builder()
    b.header(frame_id(spec))
    b.scalar("<u4", height)
    b.scalar("<u4", width)
    b.string(encoding)
    b.scalar("u1", 0)
    b.scalar("<u4", width * item)
    b.scalar("<u4", height * width * item)  # uint8[] length in bytes
    # The pixel bytes are the catalog values in little-endian order (mono16 with is_bigendian=0).
    b.data("data", spec.dtype, (spec.width,), np.arange(spec.width), sequence=False)
    return b.layout(spec, "sensor_msgs/msg/Image", _schema(IMAGE_MAIN, _header_deps()))


POSE_ARRAY_MAIN = (
    "# An array of poses with a header for global reference.\n"
    "std_msgs/Header header\n"
    "Pose[] poses\n"
)
# ROS pose element order (px, py, pz, qx, qy, qz, qw) -> catalog field index
_POSE_PERM = np.array([0, 1, 2, 4, 5, 6, 3])
_POSE_SCALE = np.array([0.01, 0.01, 0.01, 1.0, 1.0, 1.0, 1.0])  # cm -> m
POSE_MESSAGE_UNITS = "m; unit quaternion (x, y, z, w: w last)"


def pose_array_layout(spec: StreamSpec) -> CdrLayout:
    """``geometry_msgs/msg/PoseArray`` with one float64 pose per station (NaN for inactive stations)."""
    stations, nfields = spec.shape
    src = (np.arange(stations)[:, None] * nfields + _POSE_PERM[None, :]).reshape(-1)
    scale = np.tile(_POSE_SCALE, stations)
    b = _Builder()
    b.header(frame_id(spec).split("_")[0] + "_source")
    b.data("poses", np.dtype(np.float64), (stations, 7), src, scale, sequence=True)
    deps = {
        "geometry_msgs/Pose": POSE_DEFS["geometry_msgs/Pose"],
        "geometry_msgs/Point": POSE_DEFS["geometry_msgs/Point"],
        "geometry_msgs/Quaternion": POSE_DEFS["geometry_msgs/Quaternion"],
        **_header_deps(),
    }
    return b.layout(spec, "geometry_msgs/msg/PoseArray", _schema(POSE_ARRAY_MAIN, deps), units=POSE_MESSAGE_UNITS)


def array_layout(spec: StreamSpec, type_name: str, groups: Sequence[tuple[str, npt.ArrayLike]],
                 comment: str) -> CdrLayout:
    """A ``handle_msgs/msg/<type_name>``: header plus fixed-size arrays (one per group of catalog indices)."""
    ros_type = _ROS_TYPES[spec.dtype]
    b = _Builder()
    b.header(frame_id(spec))
    lines = [f"# {line}" for line in comment.splitlines()] + ["std_msgs/Header header"]
    for name, idx in groups:
        idx = np.asarray(idx)
        b.data(name, spec.dtype, (len(idx),), idx, sequence=False)
        lines.append(f"{ros_type}[{len(idx)}] {name}")
    main = "\n".join(lines) + "\n"
    return b.layout(spec, f"handle_msgs/msg/{type_name}", _schema(main, _header_deps()))


def _axis_groups(spec: StreamSpec, names: tuple[str, ...]) -> list[tuple[str, np.ndarray]]:
    """One array per last-axis name (e.g. x, y, z over faces), from a (groups, len(names)) sample."""
    grid = np.arange(spec.width).reshape(spec.shape)
    return [(n, grid[:, k]) for k, n in enumerate(names)]


def derived_layout(spec: StreamSpec) -> CdrLayout:
    """A ``handle_msgs`` type named after the stream: one array per last-axis name of a grid, else one raw array."""
    type_name = "".join(word.capitalize() for word in spec.name.replace("/", "_").split("_"))
    if len(spec.shape) == 2 and spec.axis_names:
        groups = _axis_groups(spec, spec.axis_names[1])
    else:
        groups = [("raw", np.arange(spec.width))]
    return array_layout(spec, type_name, groups, spec.description)


_JOINTS = "Raw CyberGlove II bend-sensor bytes (1..254), in catalog sensor order:\n"

# stream -> its layout, where it is a well-known type or a handle_msgs type of its own name and comment
NAMED_LAYOUTS: dict[str, Callable[[StreamSpec], CdrLayout]] = {
    "tekscan/pressure": lambda s: image_layout(s, 19, 19),
    "rubik/taxels": lambda s: image_layout(s, *s.shape),
    "sensing_can/taxels": lambda s: image_layout(s, *s.shape),
    "polhemus/pose": pose_array_layout,
    "cyberglove/joints": lambda s: array_layout(s, "CyberGloveJoints", [("raw", np.arange(s.width))],
                                                _JOINTS + " ".join(s.channels)),
    "cyberglove/joints18": lambda s: array_layout(s, "CyberGloveJoints18", [("raw", np.arange(s.width))],
                                                  _JOINTS + " ".join(s.channels)),
    "cyberglove/status": lambda s: array_layout(s, "CyberGloveStatus", [("status", [0])],
                                                "CyberGlove status byte (bit 1 button, bit 2 light)"),
    "polhemus/counters": lambda s: array_layout(
        s, "PolhemusCounters", _axis_groups(s, ("timestamp_ms", "frame")),
        "Polhemus Liberty device timestamp (ms) and frame count per station s1..s8"),
    "rubik/accel": lambda s: array_layout(s, "RubikAccel", _axis_groups(s, ("x", "y", "z")),
                                          "Raw 12-bit accelerometer per face: " + " ".join(s.axis_names[0])),
    "sensing_can/accel": lambda s: array_layout(s, "SensingCanAccel", _axis_groups(s, ("x", "y", "z")),
                                                "Raw 10-bit accelerometer per panel p0..p9"),
}


def build_layout(spec: StreamSpec) -> CdrLayout:
    """The layout of one stream: its :data:`NAMED_LAYOUTS` entry, else :func:`derived_layout`."""
    return NAMED_LAYOUTS.get(spec.name, derived_layout)(spec)


LAYOUTS: dict[str, CdrLayout] = {name: build_layout(spec) for name, spec in STREAMS.items()}


# A source stream's layout (formats/source_streams.py), built from its spec as now declared; kept
# apart from LAYOUTS, which holds the catalog's streams only.
_SOURCE_LAYOUTS: dict[str, CdrLayout] = {}


def layout(stream_name: str) -> CdrLayout:
    """The CDR layout of a catalog stream (a source stream's is built from its declared spec)."""
    spec = stream(stream_name)
    found = LAYOUTS.get(spec.name)
    if found is not None and found.stream is spec:
        return found
    found = _SOURCE_LAYOUTS.get(spec.name)
    if found is None or found.stream is not spec:
        kind = f"{spec.device.capitalize()}{spec.dtype.name.capitalize()}x{spec.width}"
        found = _SOURCE_LAYOUTS[spec.name] = array_layout(spec, kind, [("data", np.arange(spec.width))],
                                                          f"{spec.name}: " + " ".join(spec.channels))
    return found
