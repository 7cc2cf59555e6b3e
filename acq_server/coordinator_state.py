"""What the :class:`~acq_server.coordinator.Coordinator`'s mixins share, declared once.

:mod:`.notes`, :mod:`.adoption` and :mod:`.owed` are parts of the coordinator in modules of their own;
they derive from :class:`CoordinatorState`, which only declares (annotations, no values)
what ``Coordinator.__init__`` sets and the methods they call on the coordinator.
"""

from __future__ import annotations

import threading
from collections.abc import Callable
from concurrent.futures import Future, ThreadPoolExecutor
from typing import TYPE_CHECKING, Any

if TYPE_CHECKING:
    import zenoh

    from acq_common.zenoh_config import ZenohSettings

    from .audit import AuditLog
    from .registry import Registry
    from .session import SessionManifest


class CoordinatorState:
    """Declarations only: ``Coordinator.__init__`` gives every one of them its value."""

    data_dir: str
    clock: Callable[[], int]
    timeout: float
    session: SessionManifest
    registry: Registry
    audit: AuditLog
    _doc_lock: threading.RLock
    _note_pool: ThreadPoolExecutor
    _notes_pending: list[Future[Any]]
    settings: ZenohSettings
    router: zenoh.Session | None
    z: zenoh.Session | None
    _private: str | None
    _own_ep: str
    _own_password: str
    _links: Any
    _save: Callable[[], None]
    _fan_out: Callable[..., dict[str, dict[str, Any]]]
    _recording: Callable[[str, int], list[str]]
    _wait_closed: Callable[[list[str], str, int, float], dict[str, dict[str, Any] | None]]
    _check_owed: Callable[[str, dict[str, Any]], None]
