"""A camera recording as the simulated camera's source: its frames played back as recorded.

:class:`RecordedFrames` gives the camera simulator (:mod:`replay.sim_camera`) each recorded
frame's bytes, its sequence number and its send time, ``schedule(k)``: seconds from the
first frame at the recorded ``t_ns`` spacing (divided by ``speed``). The camera then serves
the recorded JPEG bytes unchanged (MJPEG passed through), so a camera client recording the
replay keeps the same pictures, numbered as they were (a frame the original dropped is
missing again). It is sent to the simulator's process (pickled) without its open file,
which it reopens there.

:func:`replay.session_replay.compare_frames` checks a replayed camera recording against it.
"""

from __future__ import annotations

import os
from typing import Any

import numpy as np

from acq_common.errors import ReplayError
from importers.frames import CameraRecording, load_camera

REPLAYABLE_ENCODINGS = ("jpeg",)  # what the camera serves as MJPEG: the recorded bytes as they are


class RecordedFrames:
    """The frames of a one-stream camera recording (JPEG) and their timing, for a camera simulator."""

    def __init__(self, recording: CameraRecording, *, speed: float = 1.0) -> None:
        if speed <= 0:
            raise ReplayError(f"speed must be positive, not {speed}")
        if len(recording.streams) != 1:
            raise ReplayError(f"{recording.path}: a camera recording of {len(recording.streams)} streams "
                              f"({', '.join(recording.streams)}): replay plays one camera's frames only")
        (self.stream, series), = recording.streams.items()
        if not len(series):
            raise ReplayError(f"{recording.path}: no frames to replay")
        sensor = recording.header.sensors.get(self.stream, {})
        encoding = sensor.get("encoding") or series.encoded(0).encoding
        if encoding not in REPLAYABLE_ENCODINGS:
            raise ReplayError(f"{recording.path}: {self.stream} holds {encoding} frames; the simulated camera "
                              f"replays {', '.join(REPLAYABLE_ENCODINGS)} frames only")
        self.path = recording.path
        self.device = recording.device
        self.speed = float(speed)
        self.size = (int(sensor["width"]), int(sensor["height"])) if "width" in sensor else None
        self.seq = np.asarray(series.seq, np.int64)
        self.t_ns = np.asarray(series.t_ns, np.int64)
        self.fps = float(sensor.get("fps") or (len(self) - 1) / max(self.duration_s * self.speed, 1e-9))
        self._rel = (self.t_ns - self.t_ns[0]).astype(np.float64) / 1e9 / self.speed
        self._series: Any = series

    def __getstate__(self) -> dict[str, Any]:
        return {**self.__dict__, "_series": None}  # the open file stays here; the simulator reopens it

    def __len__(self) -> int:
        return len(self.t_ns)

    @property
    def duration_s(self) -> float:
        """From the first frame's send time to the last's."""
        return float(self.t_ns[-1] - self.t_ns[0]) / 1e9 / self.speed

    def schedule(self, k: int) -> float | None:
        """Frame ``k``'s send time in seconds from the first frame's (None: no frame ``k``)."""
        return float(self._rel[k]) if k < len(self._rel) else None

    def frame(self, k: int) -> tuple[int, bytes]:
        """``(seq, encoded bytes)`` of frame ``k``, as recorded."""
        if self._series is None:
            self._series = load_camera(self.path).streams[self.stream]
        return int(self.seq[k]), bytes(self._series.encoded(k).data)


def load_replayable(path: str | os.PathLike) -> CameraRecording:
    """A camera recording read strictly, refused with the reason when its frames cannot be replayed."""
    recording = load_camera(path, strict=True)
    RecordedFrames(recording)
    return recording
