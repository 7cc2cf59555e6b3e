"""File-level metadata shared by both file formats: header, clock records, footer.

All three serialise to plain JSON-able dicts (``to_dict``/``from_dict``), which
is how the MCAP metadata records and the XML elements carry them.
"""

from __future__ import annotations

import socket
import time
from dataclasses import asdict, dataclass, field
from typing import Any

from .catalog import check_device, stream

FORMAT_VERSION = "1.0"
CLOSE_STATES = ("clean", "error", "disk_full", "aborted")


@dataclass
class Header:
    """Who recorded what: device identity, driver config, streams, ids."""

    device: str
    streams: list[str]
    client_id: str = "local"
    session_id: str = ""
    run_id: str = ""
    device_info: dict[str, str] = field(default_factory=dict)
    config: dict[str, Any] = field(default_factory=dict)
    host: str = field(default_factory=socket.gethostname)
    created_ns: int = field(default_factory=time.time_ns)
    format_version: str = FORMAT_VERSION

    def __post_init__(self) -> None:
        check_device(self.device)
        for name in self.streams:
            if stream(name).device != self.device:
                raise ValueError(f"stream {name} does not belong to device {self.device}")

    def to_dict(self) -> dict[str, Any]:
        return asdict(self)

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> "Header":
        known = {k: d[k] for k in cls.__dataclass_fields__ if k in d}
        return cls(**known)


@dataclass
class ClockRecord:
    """One clock observation written into a recording.

    ``kind`` is ``"ntp"`` (status of the client's NTP discipline: ntplib query
    and kernel adjtimex state) or ``"offset"`` (an NTP-style 4-timestamp
    estimate of the client clock minus the coordinator clock). ``t_ns`` is the
    client clock when it was taken; ``phase`` is prepare/run/stop.
    """

    kind: str
    t_ns: int
    phase: str = "run"
    offset_ns: int | None = None
    delay_ns: int | None = None
    error_ns: int | None = None
    fields: dict[str, Any] = field(default_factory=dict)

    def to_dict(self) -> dict[str, Any]:
        return asdict(self)

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> "ClockRecord":
        known = {k: d[k] for k in cls.__dataclass_fields__ if k in d}
        return cls(**known)


@dataclass
class StreamStats:
    count: int = 0
    first_t_ns: int | None = None
    last_t_ns: int | None = None

    def add(self, first: int, last: int, n: int) -> None:
        if n <= 0:
            return
        if self.first_t_ns is None:
            self.first_t_ns = first
        self.last_t_ns = last
        self.count += n


@dataclass
class Footer:
    """How a recording ended: counts, time span, drops, errors, close state."""

    streams: dict[str, StreamStats] = field(default_factory=dict)
    dropped: int = 0
    parse_errors: int = 0
    closed: str = "clean"
    reason: str = ""
    closed_ns: int = field(default_factory=time.time_ns)

    def to_dict(self) -> dict[str, Any]:
        return asdict(self)

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> "Footer":
        known = {k: d[k] for k in cls.__dataclass_fields__ if k in d}
        known["streams"] = {k: StreamStats(**v) for k, v in known.get("streams", {}).items()}
        return cls(**known)
