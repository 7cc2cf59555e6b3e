"""One run's recording on a client: the XML and the MCAP file, written together.

:class:`RunRecorder` opens ``<data>/<session>/run-NNN/<client>.xml`` and
``.mcap``, keeps the scheduled start/stop (client clock) and writes only the
samples with ``start <= t_ns < stop``, so every file of a run begins and ends
at the same instant. It is driven by one thread (the client's writer thread);
the acquisition thread never waits for it.

A write error (disk full, file-size limit, I/O error) closes both files with
``closed="disk_full"`` or ``"error"`` and the reason; the run then reports the
error instead of taking the client down.
"""

from __future__ import annotations

import errno
import os
import time
from dataclasses import dataclass, field
from typing import Any, Callable

import numpy as np

from acq_common.errors import ProtocolError
from acq_common.layout import run_dir
from acq_common.protocol import check_name
from formats import open_writer
from acq_common.errors import FormatError, RecorderError
from formats.frames import FrameBlock
from formats.meta import ClockRecord, Event, Header

SUFFIXES = (".xml", ".mcap")
_DISK_ERRNOS = (errno.ENOSPC, errno.EFBIG, errno.EDQUOT)
HOLD_NS = 10_000_000_000  # samples kept from before the start is scheduled (a late start command still cuts on time)


@dataclass
class StreamCount:
    count: int = 0
    first_t_ns: int | None = None
    last_t_ns: int | None = None


@dataclass
class RunSummary:
    """What a finished (or running) recording reports in the client status."""

    session: str
    run: int
    name: str = ""
    files: list[str] = field(default_factory=list)
    counts: dict[str, StreamCount] = field(default_factory=dict)
    start_ns: int | None = None  # scheduled, coordinator clock
    stop_ns: int | None = None
    closed: str = ""
    reason: str = ""
    dropped: int = 0
    parse_errors: int = 0

    def to_dict(self) -> dict[str, Any]:
        return {
            "session": self.session, "run": self.run, "name": self.name, "files": list(self.files),
            "counts": {k: {"count": v.count, "first_t_ns": v.first_t_ns, "last_t_ns": v.last_t_ns}
                       for k, v in self.counts.items()},
            "start_ns": self.start_ns, "stop_ns": self.stop_ns, "closed": self.closed, "reason": self.reason,
            "dropped": self.dropped, "parse_errors": self.parse_errors,
        }


def run_paths(data_dir: str, session: str, run: int, client_id: str) -> dict[str, str]:
    """The two file paths of one client's run (names validated, kept inside ``data_dir``)."""
    check_name(session, "session")
    check_name(client_id, "client id")
    root = os.path.realpath(data_dir)
    folder = os.path.join(root, session, run_dir(run))
    if os.path.commonpath([root, os.path.realpath(folder)]) != root:
        raise ProtocolError(f"session {session!r} resolves outside the data folder")
    return {sfx: os.path.join(folder, client_id + sfx) for sfx in SUFFIXES}


class RunRecorder:
    """Both files of one run, the scheduled cut window, and the counts."""

    def __init__(
        self,
        data_dir: str,
        header: Header,
        *,
        run: int,
        name: str = "",
        clock: Callable[[], int] = time.time_ns,
    ) -> None:
        self.clock = clock
        self.paths = run_paths(data_dir, header.session_id, run, header.client_id)
        existing = [p for p in self.paths.values() if os.path.exists(p)]
        if existing:
            raise RecorderError(
                f"{header.session_id}/{run_dir(run)}: files already exist ({', '.join(os.path.basename(p) for p in existing)}); "
                "a recording is never overwritten"
            )
        folder = os.path.dirname(self.paths[".xml"])
        try:
            os.makedirs(folder, exist_ok=True)
        except OSError as exc:
            raise RecorderError(f"cannot create {folder}: {exc.strerror}") from exc
        self.summary = RunSummary(
            session=header.session_id, run=run, name=name,
            files=[f"{run_dir(run)}/{os.path.basename(p)}" for p in self.paths.values()],
        )
        self.writers = []
        try:
            for path in self.paths.values():
                self.writers.append(open_writer(path, header))
        except (OSError, FormatError) as exc:
            self._abandon(f"cannot create recording files: {exc}")
            raise RecorderError(f"cannot create recording files in {folder}: {exc}") from exc
        self.start_client_ns: int | None = None  # the cut window, client clock
        self.stop_client_ns: int | None = None
        self.error = ""
        # Samples that came before the start was scheduled, kept for HOLD_NS: a start
        # command that reaches this client after its instant (a busy lab network or
        # machine) still cuts at the instant, not at the command's arrival.
        self._held: list[FrameBlock] = []

    # -- schedule ------------------------------------------------------------
    def schedule_start(self, client_ns: int, coord_ns: int) -> None:
        self.start_client_ns = int(client_ns)
        self.summary.start_ns = int(coord_ns)

    def schedule_stop(self, client_ns: int, coord_ns: int) -> None:
        self.stop_client_ns = int(client_ns)
        self.summary.stop_ns = int(coord_ns)

    @property
    def open(self) -> bool:
        return not self.summary.closed

    def started(self, now_ns: int | None = None) -> bool:
        now = self.clock() if now_ns is None else now_ns
        return self.start_client_ns is not None and now >= self.start_client_ns

    def due(self, grace_ns: int, now_ns: int | None = None) -> bool:
        """True once the stop time plus ``grace_ns`` (late samples in flight) has passed."""
        now = self.clock() if now_ns is None else now_ns
        return self.stop_client_ns is not None and now >= self.stop_client_ns + grace_ns

    # -- data ----------------------------------------------------------------
    def write_blocks(self, blocks: list[FrameBlock]) -> None:
        """Write the part of each block inside the window; a write error closes the run.

        Before the start is scheduled, the blocks of the last :data:`HOLD_NS` are held
        and written (cut at the start) once it is.
        """
        if not self.open:
            return
        if self.start_client_ns is None:
            self._hold(blocks)
            return
        if self._held:
            blocks, self._held = self._held + list(blocks), []
        for block in blocks:
            cut = self._cut(block)
            if cut is None:
                continue
            try:
                for w in self.writers:
                    w.write_block(cut)
            except (OSError, FormatError) as exc:
                self._fail(exc)
                return
            c = self.summary.counts.setdefault(cut.stream, StreamCount())
            if c.first_t_ns is None:
                c.first_t_ns = int(cut.t_ns[0])
            c.last_t_ns = int(cut.t_ns[-1])
            c.count += len(cut)

    def add_clock(self, record: ClockRecord) -> None:
        if not self.open:
            return
        try:
            for w in self.writers:
                w.add_clock(record)
        except (OSError, FormatError) as exc:
            self._fail(exc)

    def add_event(self, event: Event) -> bool:
        """Write an event record (a note, a marker, an outage) into both files; False if they are closed."""
        if not self.open:
            return False
        try:
            for w in self.writers:
                w.add_event(event)
        except (OSError, FormatError) as exc:
            self._fail(exc)
            return False
        return True

    def flush(self) -> None:
        if not self.open:
            return
        try:
            for w in self.writers:
                w.flush()
        except (OSError, FormatError) as exc:
            self._fail(exc)

    def _hold(self, blocks: list[FrameBlock]) -> None:
        self._held.extend(b for b in blocks if len(b))
        if self._held:
            newest = max(int(b.t_ns[-1]) for b in self._held)
            self._held = [b for b in self._held if int(b.t_ns[-1]) >= newest - HOLD_NS]

    def _cut(self, block: FrameBlock) -> FrameBlock | None:
        t = block.t_ns
        mask = t >= self.start_client_ns
        if self.stop_client_ns is not None:
            mask &= t < self.stop_client_ns
        if mask.all():
            return block
        if not mask.any():
            return None
        idx = np.flatnonzero(mask)
        return FrameBlock(block.stream, t[idx], block.seq[idx], block.values[idx], block.t_read_ns[idx])

    # -- closing -------------------------------------------------------------
    def close(self, *, closed: str = "clean", reason: str = "", dropped: int = 0, parse_errors: int = 0) -> RunSummary:
        """Write both footers and close. Idempotent; a failing footer is reported, not raised."""
        if not self.open:
            return self.summary
        self.summary.dropped, self.summary.parse_errors = dropped, parse_errors
        problems = []
        for w in self.writers:
            try:
                w.close(dropped=dropped, parse_errors=parse_errors, closed=closed, reason=reason)
            except (OSError, FormatError) as exc:
                problems.append(f"{os.path.basename(w.path)}: {exc}")
        self.summary.closed = closed
        self.summary.reason = "; ".join([reason] + problems if reason else problems)
        if problems and closed == "clean":
            self.summary.closed = "error"
        return self.summary

    def _fail(self, exc: Exception) -> None:
        err = getattr(exc, "errno", None) or getattr(exc.__cause__, "errno", None)
        state = "disk_full" if err in _DISK_ERRNOS else "error"
        what = {errno.ENOSPC: "disk full", errno.EFBIG: "file size limit reached", errno.EDQUOT: "disk quota exceeded"}
        self.error = f"write failed ({what.get(err, 'I/O error')}): {exc}"
        for w in self.writers:
            try:
                w.close(closed=state, reason=self.error)
            except Exception:  # the disk that failed the write may fail the footer too
                pass
        self.summary.closed = state
        self.summary.reason = self.error

    def _abandon(self, reason: str) -> None:
        for w in self.writers:
            try:
                w.close(closed="error", reason=reason)
            except Exception:
                pass
