"""Frames and frame blocks: the unit of data between drivers, writers and readers."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from .catalog import StreamSpec, stream


@dataclass(slots=True)
class Frame:
    """One sample of one stream.

    ``t_ns`` is Unix-epoch nanoseconds of the recording client's clock at the
    sample's instant: the device's own clock mapped to host time (see
    docs/time.md), device latency corrected; ``t_read_ns`` is the client's
    clock when the driver read it (``None``: the same as ``t_ns``, for devices
    without a clock of their own); ``seq`` is the device or driver counter used
    to detect drops; ``values`` has the stream's per-sample shape.
    """

    stream: str
    t_ns: int
    seq: int
    values: np.ndarray
    t_read_ns: int | None = None

    @property
    def read_ns(self) -> int:
        """The read time (``t_ns`` when none was given)."""
        return self.t_ns if self.t_read_ns is None else self.t_read_ns


@dataclass(slots=True)
class FrameBlock:
    """Many samples of one stream, as arrays: the fast path for bulk I/O."""

    stream: str
    t_ns: np.ndarray  # (n,) int64
    seq: np.ndarray  # (n,) int64
    values: np.ndarray  # (n, *spec.shape) catalog dtype
    t_read_ns: np.ndarray | None = None  # (n,) int64 read times; None: the same as t_ns

    def __post_init__(self) -> None:
        spec = self.spec
        self.t_ns = np.asarray(self.t_ns, dtype=np.int64).reshape(-1)
        self.seq = np.asarray(self.seq, dtype=np.int64).reshape(-1)
        self.values = spec.check_values(self.values)
        self.t_read_ns = self.t_ns if self.t_read_ns is None else np.asarray(self.t_read_ns, dtype=np.int64).reshape(-1)
        n = len(self.t_ns)
        if len(self.seq) != n or len(self.values) != n or len(self.t_read_ns) != n:
            raise ValueError(
                f"{self.stream}: block lengths differ (t_ns {n}, seq {len(self.seq)}, values {len(self.values)}, "
                f"t_read_ns {len(self.t_read_ns)})"
            )

    @property
    def spec(self) -> StreamSpec:
        return stream(self.stream)

    def __len__(self) -> int:
        return len(self.t_ns)

    @property
    def read_ns(self) -> np.ndarray:
        """The read times (``t_ns`` when none were given)."""
        return self.t_ns if self.t_read_ns is None else self.t_read_ns

    def take(self, idx: np.ndarray) -> "FrameBlock":
        """The samples at positions ``idx``."""
        return FrameBlock(self.stream, self.t_ns[idx], self.seq[idx], self.values[idx], self.read_ns[idx])

    def frames(self):
        """Iterate the block as single frames."""
        for t, s, v, r in zip(self.t_ns.tolist(), self.seq.tolist(), self.values, self.t_read_ns.tolist()):
            yield Frame(self.stream, t, s, v, r)

    @classmethod
    def from_frames(cls, stream_name: str, frames: list[Frame]) -> "FrameBlock":
        spec = stream(stream_name)
        values = np.stack([f.values for f in frames]) if frames else spec.empty(0)
        return cls(stream_name, np.array([f.t_ns for f in frames], dtype=np.int64),
                   np.array([f.seq for f in frames], dtype=np.int64), values,
                   np.array([f.read_ns for f in frames], dtype=np.int64))
