"""The state an :class:`~acq_clients.client.AcqClient` shares between its threads, declared once.

Each thread's code is a mixin of its own module; they all derive from :class:`ClientState`,
which only declares (annotations, no values) what ``AcqClient.__init__`` sets and the
methods one mixin calls on another, so a type checker sees one client everywhere.
"""

from __future__ import annotations

import queue
import threading
from collections import deque
from collections.abc import Callable
from typing import TYPE_CHECKING, Any

if TYPE_CHECKING:
    import zenoh

    from acq_common.messages import Keys
    from formats.frames import Frame

    from .client_options import ClientOptions
    from .clocksync import OffsetEstimate
    from .devices.base import Device
    from .recorder import RunRecorder, RunSummary


class ClientState:
    """Declarations only: ``AcqClient.__init__`` gives every one of them its value."""

    dev: Device
    opt: ClientOptions
    id: str
    keys: Keys
    clock: Callable[[], int]
    zsession: zenoh.Session | None  # the Zenoh session (a lab session is a folder of runs)
    connected: threading.Event
    # the run
    _lock: threading.RLock
    _schedule_lock: threading.Lock
    recorder: RunRecorder | None
    last_run: RunSummary | None
    error: str
    _run_base: tuple[int, int, dict[str, int]]
    _rates: dict[str, float]
    # acquisition -> writer
    _queue: queue.SimpleQueue[list[Frame]]
    _events: queue.SimpleQueue[dict[str, Any]]
    _writer_wake: threading.Event
    _wake_frames: int
    _produced: int
    _newest_ns: int
    _caught_up_ns: int
    _consumed: int
    _backlog_dropped: int
    _want_streaming: threading.Event
    _acq_wake: threading.Event
    _streaming: threading.Event
    _dev_ready: threading.Event
    _stop: threading.Event
    received: dict[str, int]
    _live_pending: dict[str, deque[Frame]]  # each slot's first sample, for the status thread (publishing.py)
    _live_noted: dict[str, int]  # each stream's last slot noted (acquisition thread only)
    _live_period_ns: int
    _live_wake: threading.Event
    # clock keeping
    _probe_now: threading.Event
    _probe_phase: str
    _stop_clock_written: bool
    estimate: OffsetEstimate | None
    _recent_delays: deque[tuple[int, int]]
    clock_jumps: int
    clock_warning: str
    clock_slew: dict[str, Any] | None
    _known_warned: bool
    # status, live data and files
    _status_now: threading.Event
    _status_pub: Any
    _live_pubs: dict[str, Any]
    _since: float
    _sha_cache: dict[str, tuple[int, int, str]]
    _closed_cache: dict[str, tuple[int, int, str]]
    _coord_up: bool | None
    _coord_lost_at: float | None
    _coord_up_since: float | None
    _status_seq: int
    # what one thread's code calls of the client's run lifecycle
    _finish_run: Callable[[str, str], None]
    _reschedule: Callable[[], None]
    _set_error: Callable[[str], None]
    _run_faults: Callable[[], tuple[int, dict[str, int]]]
    _coordinator_settled: Callable[[], bool]
    _note_live: Callable[[list[Any]], None]
