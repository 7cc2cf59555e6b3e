"""File-level metadata shared by both file formats: header, clock records, events, footer.

All of them serialise to plain JSON-able dicts (``to_dict``/``from_dict``), which
is how the MCAP metadata records and the XML elements carry them.
"""

from __future__ import annotations

import socket
import time
from dataclasses import asdict, dataclass, field
from typing import Any, Self

from .catalog import check_device, stream
from .source_streams import declare_from_config

FORMAT_VERSION = "1.2"  # 1.1: event records, XML block checksums; 1.2: per-sample read times, device clock records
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
        declare_from_config(self.config)  # a source device's streams: their layout is in the header
        for name in self.streams:
            if stream(name).device != self.device:
                raise ValueError(f"stream {name} does not belong to device {self.device}")

    def to_dict(self) -> dict[str, Any]:
        return asdict(self)

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> Self:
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


# Event kinds the system writes (others may appear in files from newer versions).
DEVICE_LOST = "device_lost"  # t_ns: last good sample; end_ns: first sample after it (None: never back)
DEVICE_RECONNECTED = "device_reconnected"
SOURCE_MARKER = "marker"  # a marker the source sent (an LSL markers stream): text = its value
DEVICE_REFUSED = "device_refused"  # another device answered on reconnect; detail: expected, found
DISK_ERROR = "disk_error"
SEQ_RESET = "seq_reset"
TIME_JUMP = "time_jump"
STOP_LATE = "stop_late"  # t_ns: the run's stop instant; end_ns: when the stop reached the client
NOTE = "note"
MARKER = "marker"
EVENT_KINDS = (DEVICE_LOST, DEVICE_RECONNECTED, DEVICE_REFUSED, DISK_ERROR, SEQ_RESET, TIME_JUMP, STOP_LATE, NOTE,
               MARKER)
OUTAGE_KINDS = (DEVICE_LOST, DEVICE_REFUSED, DISK_ERROR)


@dataclass
class Event:
    """Something that happened during a recording, at a time of the client's clock.

    ``end_ns`` closes an interval (the end of an outage; ``None`` for an instant,
    or an outage that never ended); ``stream`` names the stream it concerns
    (empty: the whole device); ``text`` is for people; ``detail`` holds
    JSON-able facts (the identities of a refused device, an offset jump).
    """

    t_ns: int
    kind: str
    end_ns: int | None = None
    stream: str = ""
    text: str = ""
    detail: dict[str, Any] = field(default_factory=dict)

    def __post_init__(self) -> None:
        if not self.kind or not self.kind.replace("_", "").isalnum():
            raise ValueError(f"event kind must be a word of letters, digits and _, not {self.kind!r}")
        if self.end_ns is not None and self.end_ns < self.t_ns:
            raise ValueError(f"event {self.kind} ends ({self.end_ns}) before it starts ({self.t_ns})")

    @property
    def duration_ns(self) -> int:
        """How long it lasted (0 for an instant or an interval still open)."""
        return 0 if self.end_ns is None else self.end_ns - self.t_ns

    def to_dict(self) -> dict[str, Any]:
        return asdict(self)

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> "Event":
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
    rejected: dict[str, int] = field(default_factory=dict)  # frames the driver refused, by reason
    closed: str = "clean"
    reason: str = ""
    closed_ns: int = field(default_factory=time.time_ns)
    events: int = 0  # event records written
    outage_ns: int = 0  # total time of the outages among them (closed intervals)

    def to_dict(self) -> dict[str, Any]:
        return asdict(self)

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> "Footer":
        known = {k: d[k] for k in cls.__dataclass_fields__ if k in d}
        known["streams"] = {k: StreamStats(**v) for k, v in known.get("streams", {}).items()}
        return cls(**known)
