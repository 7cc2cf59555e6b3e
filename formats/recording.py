"""In-memory recordings: what every reader produces and every importer returns."""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

import numpy as np

from acq_common.extras import import_extra

from .catalog import StreamSpec, stream
from .frames import FrameBlock
from .meta import OUTAGE_KINDS, ClockRecord, Event, Footer, Header


@dataclass
class StreamData:
    """All samples of one stream: ``t_ns`` (n,), ``seq`` (n,), ``values`` (n, *shape).

    ``t_ns`` is each sample's instant (the device clock mapped to host time);
    ``t_read_ns`` the instant the client read it (files written before read
    times were recorded give ``t_ns`` there).
    """

    name: str
    t_ns: np.ndarray
    seq: np.ndarray
    values: np.ndarray
    t_read_ns: np.ndarray | None = None
    # the layout when it was read: a source stream's name may be declared again with another
    # layout by the next file read (formats/source_streams.py)
    layout: StreamSpec | None = field(default=None, repr=False, compare=False)

    def __post_init__(self) -> None:
        if self.t_read_ns is None:
            self.t_read_ns = self.t_ns
        if self.layout is None:
            self.layout = stream(self.name)

    @property
    def spec(self) -> StreamSpec:
        assert self.layout is not None, "set in __post_init__"
        return self.layout

    @property
    def channels(self) -> tuple[str, ...]:
        return self.spec.channels

    def __len__(self) -> int:
        return len(self.t_ns)

    @property
    def read_ns(self) -> np.ndarray:
        """The read times (``t_ns`` when none were given)."""
        return self.t_ns if self.t_read_ns is None else self.t_read_ns

    @classmethod
    def concat(cls, name: str, blocks: list[FrameBlock]) -> "StreamData":
        spec = stream(name)
        if not blocks:
            return cls(name, np.empty(0, np.int64), np.empty(0, np.int64), spec.empty(0))
        return cls(
            name,
            np.concatenate([b.t_ns for b in blocks]),
            np.concatenate([b.seq for b in blocks]),
            np.concatenate([b.values for b in blocks]),
            np.concatenate([b.t_read_ns for b in blocks]),
        )

    def to_pandas(self):
        pd = import_extra("pandas", "DataFrames")

        flat = self.values.reshape(len(self), -1)
        df = pd.DataFrame(flat, columns=list(self.channels))
        df.insert(0, "seq", self.seq)
        df.insert(0, "t_ns", self.t_ns)
        return df


@dataclass
class Recording:
    """One client's recording of one run.

    ``meta`` holds ``header`` (:class:`Header`), ``clock`` (list of
    :class:`ClockRecord`), ``events`` (list of :class:`Event`: outages, notes,
    markers) and ``footer`` (:class:`Footer`, or ``None`` when the file was cut
    before it). ``problems`` lists what a non-strict read skipped or found
    damaged.
    """

    path: str
    format: str
    header: Header
    clock: list[ClockRecord] = field(default_factory=list)
    footer: Footer | None = None
    streams: dict[str, StreamData] = field(default_factory=dict)
    problems: list[str] = field(default_factory=list)
    events: list[Event] = field(default_factory=list)
    clock_fit: Any = None  # importers.align.OffsetFit once aligned to the coordinator timebase

    @property
    def device(self) -> str:
        return self.header.device

    @property
    def meta(self) -> dict[str, Any]:
        return {"header": self.header, "clock": self.clock, "events": self.events, "footer": self.footer}

    @property
    def outages(self) -> list[Event]:
        """The events that mean samples are missing: device lost or refused, disk errors."""
        return [e for e in self.events if e.kind in OUTAGE_KINDS]

    def to_pandas(self) -> dict[str, Any]:
        """One DataFrame per stream, keyed by stream name."""
        return {name: s.to_pandas() for name, s in self.streams.items()}
