"""How a client runs: everything but the device (:class:`ClientOptions`)."""

from __future__ import annotations

import time
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

from acq_common import messages
from acq_common.zenoh_config import ZenohSettings

from .ntpstatus import kernel_clock_state


@dataclass
class ClientOptions:
    """How a client runs (everything but the device)."""

    client_id: str
    data_dir: str
    zenoh: ZenohSettings = field(default_factory=ZenohSettings)
    ntp_server: str | None = None
    ntp_port: int = 123
    status_period_s: float = 1.0
    # 30 Hz per stream looks live in a viewer; the samples go out DROP, low priority
    live_hz: float = 30.0
    probe_period_s: float = 5.0
    probe_count: int = 8
    stop_grace_s: float = 0.3  # samples stamped before the stop may still be in flight
    # A run closes once its device's samples have reached the stop (device time): a host that
    # held the reader back at the stop leaves them waiting in the port, not lost. A device that
    # streams but never gets there (or a reader starved for longer) closes it this long after
    # the stop; a silent one is lost sooner (its driver's silence timeout).
    stop_wait_s: float = 3.0
    max_backlog: int = 2_000_000  # frames queued for the writer before acquisition starts dropping
    # A fast device's frames are written about this often, one block per stream and file.
    # Longer saves little CPU but holds the interpreter lock longer per write, delaying the
    # reads (docs/results/observations.md). A slow device's are written WRITE_MIN_FRAMES at
    # a time, or every RUN_WAIT_S.
    write_interval_s: float = 0.02
    # During a run, an offset estimate further than this from the previous one is not applied:
    # it is written to the files flagged as a jump and reported (a forged or broken time reference
    # must not move the run's cut instants). NTP-disciplined clocks move by far less.
    max_offset_jump_ns: int = 50_000_000
    read_priority: bool = True  # the reading thread asks for a higher priority (acq_common/priority.py)
    clock: Callable[[], int] = time.time_ns
    # The kernel's clock discipline state (read-only adjtimex); the tests give a slewing one, which
    # this machine's clock must never be made to do.
    kernel_clock: Callable[[], dict[str, Any]] = kernel_clock_state

    def __post_init__(self) -> None:
        messages.check_name(self.client_id, "client id")
