"""A camera recording as the simulated cameras' sources: its frames played back as recorded.

A camera client records one stream per capture node (one colour camera; a stereo pair's
two; a depth camera's colour and depth nodes). :class:`RecordedCamera` makes one
:class:`RecordedFrames` per stream, in the recording's order, so one simulated camera
(:mod:`replay.sim_camera`) plays each stream back and a client opening them in that order
records the same stream names again (:func:`acq_clients.devices.camera.stream_names`).

:class:`RecordedFrames` gives its camera simulator each recorded frame's bytes, its
sequence number and its send time, ``schedule(k)``: seconds from the recording's first
frame (of any stream: the streams keep their recorded offsets, so their frames pair as
they did) at the recorded ``t_ns`` spacing, divided by ``speed``. What the camera serves
(:data:`SERVED_FORMATS`): a JPEG frame's bytes unchanged (MJPEG passed through, as a
YUYV-captured frame was already stored as JPEG), so the replay keeps the same pictures;
a 16-bit PNG depth frame decoded to the raw Z16 the client captures depth as (and
encodes to PNG again). H.264 is refused: serving it would mean decoding and encoding the
pictures again, which no longer replays the recorded bytes. A frame the original dropped
is missing again (its number skipped). It is sent to the simulator's process (pickled)
without its open file, which it reopens there.

:func:`replay.frames_check.compare_frames` checks a replayed camera recording against it.
"""

from __future__ import annotations

import os
from typing import Any

import numpy as np

from acq_clients.devices.camera import stream_names
from acq_common.errors import DeviceOptionError, FormatError, ReplayError
from formats.catalog import encoded_stream
from importers.frames import CameraRecording, FrameSeries, load_camera

# recorded encoding -> (what a decoded picture must be, the capture format the simulated camera serves it as)
SERVED_FORMATS: dict[str, tuple[str, str]] = {"jpeg": ("rgb8", "mjpeg"), "png": ("mono16", "z16")}


class RecordedFrames:
    """One stream of a camera recording (JPEG colour, or 16-bit PNG depth) and its timing, for a
    camera simulator; ``t0_ns`` is the instant its schedule counts from (default its first frame)."""

    def __init__(self, recording: CameraRecording, stream: str | None = None, *, speed: float = 1.0,
                 t0_ns: int | None = None) -> None:
        if speed <= 0:
            raise ReplayError(f"speed must be positive, not {speed}")
        if stream is None:
            if len(recording.streams) != 1:
                raise ReplayError(f"{recording.path}: {len(recording.streams)} streams: name the one to replay")
            stream = next(iter(recording.streams))
        series = recording.streams[stream]
        if not len(series):
            raise ReplayError(f"{recording.path}: {stream} has no frames to replay")
        sensor = recording.header.sensors.get(stream, {})
        self.stream = stream
        self.path = recording.path
        self.device = recording.device
        self.speed = float(speed)
        self.format = served_format(recording, stream, sensor.get("encoding") or series.encoded(0).encoding)
        self.size = (int(sensor["width"]), int(sensor["height"])) if "width" in sensor else None
        self.seq = np.asarray(series.seq, np.int64)
        self.t_ns = np.asarray(series.t_ns, np.int64)
        t0 = int(self.t_ns[0]) if t0_ns is None else int(t0_ns)
        if t0 > self.t_ns[0]:
            raise ReplayError(f"{recording.path}: {stream}'s first frame falls before its schedule's start")
        self._rel = (self.t_ns - t0).astype(np.float64) / 1e9 / self.speed
        self.fps = float(sensor.get("fps") or (len(self) - 1) / max(float(self.t_ns[-1] - self.t_ns[0]) / 1e9, 1e-9))
        self._series: FrameSeries | None = series
        self._check_first_frame()

    def __getstate__(self) -> dict[str, Any]:
        return {**self.__dict__, "_series": None}  # the open file stays here; the simulator reopens it

    def __len__(self) -> int:
        return len(self.t_ns)

    @property
    def duration_s(self) -> float:
        """From its schedule's start to its last frame's send time."""
        return float(self._rel[-1])

    def schedule(self, k: int) -> float | None:
        """Frame ``k``'s send time in seconds from the schedule's start (None: no frame ``k``)."""
        return float(self._rel[k]) if k < len(self._rel) else None

    def frame(self, k: int) -> tuple[int, bytes]:
        """``(seq, bytes served)`` of frame ``k``: a JPEG as recorded, a depth PNG decoded to Z16."""
        if self._series is None:
            self._series = load_camera(self.path).streams[self.stream]
        if self.format == "mjpeg":
            return int(self.seq[k]), bytes(self._series.encoded(k).data)
        return int(self.seq[k]), self._depth(k).astype("<u2").tobytes()

    def _depth(self, k: int) -> np.ndarray:
        assert self._series is not None
        try:
            depth = self._series.picture(k)
        except (OSError, ValueError, FormatError) as exc:  # PIL's refusal of a damaged PNG
            raise ReplayError(f"{self.path}: {self.stream} frame {k} (seq {self.seq[k]}) does not decode: {exc}") from exc
        if depth.dtype != np.uint16 or depth.ndim != 2 or (self.size and depth.shape[::-1] != self.size):
            raise ReplayError(f"{self.path}: {self.stream} frame {k} (seq {self.seq[k]}) is a {depth.dtype} picture "
                              f"of {'x'.join(map(str, depth.shape[::-1]))}, not 16-bit depth of the recorded size")
        return depth

    def _check_first_frame(self) -> None:
        """A depth stream whose first frame is not 16-bit of its size is refused before the replay starts."""
        if self.format == "z16":
            self._depth(0)


def served_format(recording: CameraRecording, stream: str, encoding: str) -> str:
    """The capture format a simulated camera serves ``stream``'s frames in, or the reason it cannot."""
    if encoding == "h264":
        raise ReplayError(f"{recording.path}: {stream} holds H.264 frames: serving them would decode and encode "
                          "the pictures again, not replay the recorded bytes")
    pixel = encoded_stream(stream).pixel
    if encoding not in SERVED_FORMATS or SERVED_FORMATS[encoding][0] != pixel:
        raise ReplayError(f"{recording.path}: {stream} holds {encoding} frames of {pixel} pictures; the simulated "
                          f"camera replays JPEG colour and 16-bit PNG depth")
    return SERVED_FORMATS[encoding][1]


class RecordedCamera:
    """Every stream of a camera recording as a :class:`RecordedFrames` (``nodes``, in the recording's
    order), their schedules counted from the recording's first frame."""

    def __init__(self, recording: CameraRecording, *, speed: float = 1.0) -> None:
        names = list(recording.header.streams)
        if not names or set(names) != set(recording.streams):
            raise ReplayError(f"{recording.path}: the header names streams {', '.join(names) or 'none'}, the file "
                              f"holds frames of {', '.join(recording.streams) or 'none'}")
        empty = [n for n in names if not len(recording.streams[n])]
        if empty:
            raise ReplayError(f"{recording.path}: no frames to replay in {', '.join(empty)}")
        self.path = recording.path
        self.device = recording.device
        self.nodes = [RecordedFrames(recording, n, speed=speed, t0_ns=_first(recording)) for n in names]
        formats = [node.format for node in self.nodes]
        try:
            again = stream_names(formats)
        except DeviceOptionError as exc:
            raise ReplayError(f"{recording.path}: streams {', '.join(names)}: {exc}") from exc
        if again != names:
            raise ReplayError(f"{recording.path}: streams {', '.join(names)}: a camera client of these nodes "
                              f"({', '.join(formats)}) records {', '.join(again)}")

    def __len__(self) -> int:
        return sum(len(n) for n in self.nodes)

    @property
    def duration_s(self) -> float:
        """From the recording's first frame to its last one's send time."""
        return max(n.duration_s for n in self.nodes)


def _first(recording: CameraRecording) -> int:
    return min(int(s.t_ns[0]) for s in recording.streams.values())


def load_replayable(path: str | os.PathLike) -> CameraRecording:
    """A camera recording read strictly, refused with the reason when its frames cannot be replayed."""
    recording = load_camera(path, strict=True)
    RecordedCamera(recording)
    return recording
