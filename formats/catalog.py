"""The stream catalog: the one declaration of every device stream.

Writers, readers, drivers, simulators and models take layouts from here and
nowhere else. A *stream* is one typed signal of a device; each sample of it has
the per-sample ``shape`` below and element ``dtype``. Channel names are the
row-major flattening of that shape (what a CSV column or DataFrame column is
called).

Facts come from the device descriptions in the project docs (docs/devices.md).
"""

from __future__ import annotations

from dataclasses import dataclass, field
from math import prod

import numpy as np

from acq_common.errors import UnknownStreamError

DEVICES: tuple[str, ...] = ("tekscan", "cyberglove", "polhemus", "rubik", "sensing_can")
# Devices whose streams take their layout from the source at run time (an LSL stream's
# channel count and format come from its info): see formats/source_streams.py.
LSL_DEVICE = "lsl"  # the streams of a Lab Streaming Layer client (their layouts come from the outlets)
SOURCE_DEVICES: tuple[str, ...] = (LSL_DEVICE,)
# What each device is called in messages and panels.
DEVICE_TITLES: dict[str, str] = {
    "tekscan": "Tekscan Grip",
    "cyberglove": "CyberGlove II",
    "polhemus": "Polhemus Liberty",
    "rubik": "Rubik cube",
    "sensing_can": "sensing can",
}


@dataclass(frozen=True)
class StreamSpec:
    """Layout and nominal timing of one stream.

    ``name`` is ``"<device>/<signal>"``. ``value_range`` is the range a valid
    raw sample can take (inclusive), used by simulators and validation.
    """

    name: str
    dtype: np.dtype
    shape: tuple[int, ...]
    channels: tuple[str, ...]
    units: str
    rate_hz: float
    max_rate_hz: float
    value_range: tuple[float, float]
    description: str = ""
    axis_names: tuple[tuple[str, ...], ...] = field(default=(), compare=False)

    def __post_init__(self) -> None:
        if len(self.channels) != prod(self.shape):
            raise ValueError(f"{self.name}: {len(self.channels)} channels for shape {self.shape}")

    @property
    def device(self) -> str:
        return self.name.split("/", 1)[0]

    @property
    def signal(self) -> str:
        return self.name.split("/", 1)[1]

    @property
    def width(self) -> int:
        """Number of scalar values in one sample."""
        return prod(self.shape)

    @property
    def sample_nbytes(self) -> int:
        return self.width * self.dtype.itemsize

    def empty(self, n: int = 0) -> np.ndarray:
        """An uninitialised value block for ``n`` samples."""
        return np.empty((n, *self.shape), dtype=self.dtype)

    def check_values(self, values: np.ndarray) -> np.ndarray:
        """Return ``values`` as a block of shape (n, *shape) with the catalog dtype."""
        arr = np.asarray(values)
        if arr.shape[1:] != self.shape:
            arr = arr.reshape((-1, *self.shape))
        return arr.astype(self.dtype, copy=False)


def _grid_channels(prefix: str, axes: tuple[tuple[str, ...], ...]) -> tuple[str, ...]:
    names = [prefix] if prefix else [""]
    for axis in axes:
        names = [f"{n}.{a}" if n else a for n in names for a in axis]
    return tuple(names)


def _indexed(prefix: str, n: int) -> tuple[str, ...]:
    width = len(str(n - 1))
    return tuple(f"{prefix}{i:0{width}d}" for i in range(n))


# --- Tekscan Grip -----------------------------------------------------------
TEKSCAN_ELEMENTS = 361
TEKSCAN_PRESSURE = StreamSpec(
    name="tekscan/pressure",
    dtype=np.dtype(np.uint8),
    shape=(TEKSCAN_ELEMENTS,),
    channels=_indexed("e", TEKSCAN_ELEMENTS),
    units="raw",
    rate_hz=500.0,
    max_rate_hz=850.0,
    value_range=(0, 255),
    description="Raw 8-bit pressure of the 361 Grip sensing elements, sensor columns concatenated.",
)

# --- CyberGlove II ----------------------------------------------------------
# Sensor order as the glove reports it (22-sensor model); the 18-sensor model
# drops the four DIP joints.
CYBERGLOVE_SENSORS_22: tuple[str, ...] = (
    "thumb_rotation", "thumb_mcp", "thumb_ip", "thumb_abduction",
    "index_mcp", "index_pip", "index_dip",
    "middle_mcp", "middle_pip", "middle_dip", "middle_index_abduction",
    "ring_mcp", "ring_pip", "ring_dip", "ring_middle_abduction",
    "little_mcp", "little_pip", "little_dip", "little_ring_abduction",
    "palm_arch", "wrist_flexion", "wrist_abduction",
)
CYBERGLOVE_SENSORS_18: tuple[str, ...] = tuple(n for n in CYBERGLOVE_SENSORS_22 if not n.endswith("_dip"))
CYBERGLOVE_JOINTS = StreamSpec(
    name="cyberglove/joints",
    dtype=np.dtype(np.uint8),
    shape=(22,),
    channels=CYBERGLOVE_SENSORS_22,
    units="raw",
    rate_hz=100.0,
    max_rate_hz=150.0,
    value_range=(1, 254),
    description="Raw bend-sensor bytes of the 22-sensor glove (1..254; angle scale (v-1)/254).",
)
CYBERGLOVE_JOINTS18 = StreamSpec(
    name="cyberglove/joints18",
    dtype=np.dtype(np.uint8),
    shape=(18,),
    channels=CYBERGLOVE_SENSORS_18,
    units="raw",
    rate_hz=100.0,
    max_rate_hz=150.0,
    value_range=(1, 254),
    description="Raw bend-sensor bytes of the 18-sensor glove (no DIP sensors).",
)
CYBERGLOVE_STATUS = StreamSpec(
    name="cyberglove/status",
    dtype=np.dtype(np.uint8),
    shape=(1,),
    channels=("status",),
    units="bits",
    rate_hz=100.0,
    max_rate_hz=150.0,
    value_range=(0, 255),
    description="Status byte of each record when enabled (bit 1 button, bit 2 light).",
)

# --- Polhemus Liberty -------------------------------------------------------
POLHEMUS_MAX_STATIONS = 8
POLHEMUS_POSE_FIELDS = ("x", "y", "z", "qw", "qx", "qy", "qz")
_STATIONS = tuple(f"s{i}" for i in range(1, POLHEMUS_MAX_STATIONS + 1))
POLHEMUS_POSE = StreamSpec(
    name="polhemus/pose",
    dtype=np.dtype(np.float32),
    shape=(POLHEMUS_MAX_STATIONS, len(POLHEMUS_POSE_FIELDS)),
    channels=_grid_channels("", (_STATIONS, POLHEMUS_POSE_FIELDS)),
    units="cm; unit quaternion (w first)",
    rate_hz=240.0,
    max_rate_hz=240.0,
    value_range=(-500.0, 500.0),
    description="Per station position (cm, source frame) and orientation quaternion; NaN rows for inactive stations.",
    axis_names=(_STATIONS, POLHEMUS_POSE_FIELDS),
)
POLHEMUS_COUNTERS_FIELDS = ("timestamp_ms", "frame")
POLHEMUS_COUNTERS = StreamSpec(
    name="polhemus/counters",
    dtype=np.dtype(np.uint32),
    shape=(POLHEMUS_MAX_STATIONS, len(POLHEMUS_COUNTERS_FIELDS)),
    channels=_grid_channels("", (_STATIONS, POLHEMUS_COUNTERS_FIELDS)),
    units="ms; count",
    rate_hz=240.0,
    max_rate_hz=240.0,
    value_range=(0, 2**32 - 1),
    description="Device timestamp and frame count per station (0 where not in the output list or inactive).",
    axis_names=(_STATIONS, POLHEMUS_COUNTERS_FIELDS),
)

# --- Rubik cube -------------------------------------------------------------
RUBIK_FACES: tuple[str, ...] = ("green", "white", "orange", "blue", "red", "yellow")
RUBIK_TAXELS_PER_FACE = 9
_TAXEL_IDS = tuple(f"t{i}" for i in range(RUBIK_TAXELS_PER_FACE))
_AXES = ("x", "y", "z")
RUBIK_TAXELS = StreamSpec(
    name="rubik/taxels",
    dtype=np.dtype(np.uint16),
    shape=(len(RUBIK_FACES), RUBIK_TAXELS_PER_FACE),
    channels=_grid_channels("", (RUBIK_FACES, _TAXEL_IDS)),
    units="raw",
    rate_hz=100.0,
    max_rate_hz=100.0,
    value_range=(0, 4095),
    description="Raw 12-bit tactile regions, 9 per face.",
    axis_names=(RUBIK_FACES, _TAXEL_IDS),
)
RUBIK_ACCEL = StreamSpec(
    name="rubik/accel",
    dtype=np.dtype(np.uint16),
    shape=(len(RUBIK_FACES), 3),
    channels=_grid_channels("", (RUBIK_FACES, _AXES)),
    units="raw",
    rate_hz=100.0,
    max_rate_hz=100.0,
    value_range=(0, 4095),
    description="Raw 3-axis accelerometer of each face.",
    axis_names=(RUBIK_FACES, _AXES),
)

# --- Sensing can ------------------------------------------------------------
CAN_PANELS = 10
CAN_ELEMENTS_PER_PANEL = 4
_PANELS = tuple(f"p{i}" for i in range(CAN_PANELS))
SENSING_CAN_TAXELS = StreamSpec(
    name="sensing_can/taxels",
    dtype=np.dtype(np.uint8),
    shape=(CAN_PANELS, CAN_ELEMENTS_PER_PANEL),
    channels=_grid_channels("", (_PANELS, tuple(f"e{i}" for i in range(CAN_ELEMENTS_PER_PANEL)))),
    units="raw",
    rate_hz=100.0,
    max_rate_hz=100.0,
    value_range=(0, 255),
    description="Raw 8-bit tactile elements, 4 per vertical panel.",
    axis_names=(_PANELS, tuple(f"e{i}" for i in range(CAN_ELEMENTS_PER_PANEL))),
)
SENSING_CAN_ACCEL = StreamSpec(
    name="sensing_can/accel",
    dtype=np.dtype(np.uint16),
    shape=(CAN_PANELS, 3),
    channels=_grid_channels("", (_PANELS, _AXES)),
    units="raw",
    rate_hz=100.0,
    max_rate_hz=100.0,
    value_range=(0, 1023),
    description="Raw 10-bit 3-axis accelerometer of each panel.",
    axis_names=(_PANELS, _AXES),
)

STREAMS: dict[str, StreamSpec] = {
    s.name: s
    for s in (
        TEKSCAN_PRESSURE,
        CYBERGLOVE_JOINTS,
        CYBERGLOVE_JOINTS18,
        CYBERGLOVE_STATUS,
        POLHEMUS_POSE,
        POLHEMUS_COUNTERS,
        RUBIK_TAXELS,
        RUBIK_ACCEL,
        SENSING_CAN_TAXELS,
        SENSING_CAN_ACCEL,
    )
}

# The streams a device records by default (variants such as joints18 or the
# optional status stream are chosen by the driver from the device's answers).
DEFAULT_STREAMS: dict[str, tuple[str, ...]] = {
    "tekscan": ("tekscan/pressure",),
    "cyberglove": ("cyberglove/joints",),
    "polhemus": ("polhemus/pose", "polhemus/counters"),
    "rubik": ("rubik/taxels", "rubik/accel"),
    "sensing_can": ("sensing_can/taxels", "sensing_can/accel"),
}


# --- Encoded frames (cameras) -----------------------------------------------
# A second kind of stream beside the fixed-width one above: each sample is one
# encoded picture of variable size (JPEG, PNG), kept as its bytes and indexed
# per frame (formats/camera/). Fixed-width readers and writers never see them.
FRAME_DEVICES: tuple[str, ...] = ("camera",)


@dataclass(frozen=True)
class EncodedStreamSpec:
    """An encoded-frame stream: one picture per sample, stored as its encoded bytes.

    ``encodings`` are the formats a file may hold for it (the first is the default):
    ``jpeg``/``png`` as ``foxglove.CompressedImage``, ``h264`` as ``foxglove.CompressedVideo``; ``pixel`` says what a decoded picture
    is (``rgb8``: 8-bit colour; ``mono16``: 16-bit depth in ``units``).
    """

    name: str
    encodings: tuple[str, ...]
    pixel: str
    units: str
    rate_hz: float
    max_rate_hz: float
    description: str = ""
    kind: str = "frames"

    @property
    def device(self) -> str:
        return self.name.split("/", 1)[0]

    @property
    def signal(self) -> str:
        return self.name.split("/", 1)[1]


CAMERA_COLOR = EncodedStreamSpec(
    name="camera/color", encodings=("jpeg", "png", "h264"), pixel="rgb8", units="8-bit sRGB",
    rate_hz=30.0, max_rate_hz=120.0,
    description="Colour pictures as the camera encodes them (MJPEG passed through) or as the client encodes "
                "them (JPEG, or H.264 for long runs: one access unit per frame, key frames with SPS/PPS).",
)
CAMERA_DEPTH = EncodedStreamSpec(
    name="camera/depth", encodings=("png",), pixel="mono16", units="mm",
    rate_hz=30.0, max_rate_hz=90.0,
    description="Depth pictures (V4L2 Z16) as 16-bit greyscale PNG, one count per millimetre.",
)
# A stereo pair's two cameras, recorded by one client as two streams paired by time.
CAMERA_LEFT = EncodedStreamSpec(
    name="camera/left", encodings=CAMERA_COLOR.encodings, pixel="rgb8", units="8-bit sRGB",
    rate_hz=30.0, max_rate_hz=120.0, description="The left camera of a stereo pair, as camera/color.",
)
CAMERA_RIGHT = EncodedStreamSpec(
    name="camera/right", encodings=CAMERA_COLOR.encodings, pixel="rgb8", units="8-bit sRGB",
    rate_hz=30.0, max_rate_hz=120.0, description="The right camera of a stereo pair, as camera/color.",
)
ENCODED_STREAMS: dict[str, EncodedStreamSpec] = {
    s.name: s for s in (CAMERA_COLOR, CAMERA_DEPTH, CAMERA_LEFT, CAMERA_RIGHT)}
DEFAULT_FRAME_STREAMS: dict[str, tuple[str, ...]] = {"camera": ("camera/color",)}


def encoded_stream(name: str) -> EncodedStreamSpec:
    """Look up an encoded-frame stream by its full name, with a clear error for unknown names."""
    try:
        return ENCODED_STREAMS[name]
    except KeyError:
        raise UnknownStreamError(f"unknown frame stream {name!r}; known: {', '.join(ENCODED_STREAMS)}") from None


def stream(name: str) -> StreamSpec:
    """Look up a stream by its full name, with a clear error for unknown names.

    A stream of a source device (``SOURCE_DEVICES``) is found once its layout has been
    declared (``formats.source_streams.declare``: by the driver that opened it, or by the
    header of the file that holds it).
    """
    try:
        return STREAMS[name]
    except KeyError:
        pass
    try:
        return SOURCE_STREAMS[name]
    except KeyError:
        if name.split("/", 1)[0] in SOURCE_DEVICES:
            raise UnknownStreamError(f"stream {name!r} of a source device has no declared layout "
                                     "(its file's header declares it)") from None
        raise UnknownStreamError(f"unknown stream {name!r}; known: {', '.join(STREAMS)}") from None


def known_stream(name: str) -> bool:
    """Whether ``name`` is a catalog stream or a declared source stream."""
    return name in STREAMS or name in SOURCE_STREAMS


# Source streams declared in this process (name -> spec); filled only by formats.source_streams.
SOURCE_STREAMS: dict[str, StreamSpec] = {}


def device_streams(device: str) -> tuple[StreamSpec, ...]:
    """All catalog streams of ``device`` (default ones first)."""
    check_device(device)
    defaults = [STREAMS[n] for n in DEFAULT_STREAMS[device]]
    extra = [s for s in STREAMS.values() if s.device == device and s not in defaults]
    return tuple(defaults + extra)


def check_device(device: str) -> str:
    if device not in DEVICES and device not in SOURCE_DEVICES:
        raise UnknownStreamError(f"unknown device {device!r}; known: {', '.join(DEVICES + SOURCE_DEVICES)}")
    return device


def check_any_device(device: str) -> str:
    """``device`` if the catalog knows it: a device of samples, of a source's streams (LSL) or of
    encoded frames."""
    known = DEVICES + SOURCE_DEVICES + FRAME_DEVICES
    if device not in known:
        raise UnknownStreamError(f"unknown device {device!r}; known: {', '.join(known)}")
    return device


def default_streams(device: str) -> tuple[str, ...]:
    """The streams ``device`` records by default, of any kind (none for a source device: its
    driver declares the streams it finds)."""
    check_any_device(device)
    return DEFAULT_STREAMS.get(device) or DEFAULT_FRAME_STREAMS.get(device, ())
