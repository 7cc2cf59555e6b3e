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
import json
import os
import time
from collections.abc import Mapping
from dataclasses import dataclass, field
from typing import Any, Callable

import numpy as np

from acq_clients.reserve import DiskReserve
from acq_common.errors import FormatError, ProtocolError, RecorderError
from acq_common.folders import run_dir
from acq_common.messages import START_HOLD_NS, check_name
from formats import format_for_suffix, open_reader, open_writer, preload
from formats.catalog import stream
from formats.coverage import GapTracker, tracker_for
from formats.frames import FrameBlock
from formats.meta import (
    DEVICE_LOST,
    DEVICE_RECONNECTED,
    DISK_ERROR,
    OUTAGE_KINDS,
    SOURCE_MARKER,
    ClockRecord,
    Event,
    Header,
    StreamStats,
)

SUFFIXES = (".xml", ".mcap")


def preload_writers() -> None:
    """Import the writers of a run's files now, so that a prepare does not (see :func:`formats.preload`)."""
    preload(*(format_for_suffix("run" + sfx) for sfx in SUFFIXES))


def jsonable(d: Any) -> Any:
    """``d`` as the files' metadata hold it: JSON types only (anything else as its ``str``)."""
    return json.loads(json.dumps(d, default=str))


_DISK_ERRNOS = (errno.ENOSPC, errno.EFBIG, errno.EDQUOT)


@dataclass
class StreamCount:
    count: int = 0
    first_t_ns: int | None = None
    last_t_ns: int | None = None
    rate_hz: float | None = None  # nominal
    gaps: GapTracker = field(default_factory=GapTracker)

    def to_dict(self, *, gap_list: bool = False) -> dict[str, Any]:
        gaps = self.gaps.to_dict()
        if not gap_list:
            gaps.pop("gap_list")
        return {"count": self.count, "first_t_ns": self.first_t_ns, "last_t_ns": self.last_t_ns,
                "rate_hz": self.rate_hz, "gaps": gaps}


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
    rejected: dict[str, int] = field(default_factory=dict)  # frames the driver refused, by reason
    outages: list[dict[str, Any]] = field(default_factory=list)  # device lost/refused during the run
    # How long after its instant the stop came, when samples from after it had been written by
    # then (a file cannot take back what it has written); 0: the cut at the stop is exact.
    stop_late_ns: int = 0
    # After a write error the files may hold different samples: what each one holds, counted
    # back from the file (``counts`` then gives what both hold).
    file_counts: dict[str, dict[str, int]] | None = None

    def to_dict(self) -> dict[str, Any]:
        return {
            "session": self.session, "run": self.run, "name": self.name, "files": list(self.files),
            "counts": {k: v.to_dict() for k, v in self.counts.items()},
            "start_ns": self.start_ns, "stop_ns": self.stop_ns, "closed": self.closed, "reason": self.reason,
            "dropped": self.dropped, "parse_errors": self.parse_errors, "rejected": dict(self.rejected),
            "outages": [dict(o) for o in self.outages[-50:]], "n_outages": len(self.outages),
            **({"stop_late_ns": self.stop_late_ns} if self.stop_late_ns else {}),
            **({"file_counts": self.file_counts} if self.file_counts is not None else {}),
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


@dataclass
class Held:
    """What a recording file holds, counted from it."""

    streams: dict[str, StreamStats] = field(default_factory=dict)
    events: int = 0
    outage_ns: int = 0


def count_samples(path: str) -> Held:
    """The samples (per stream) and events a (maybe cut) recording file holds, read leniently."""
    out = Held()
    try:
        with open_reader(path, strict=False) as reader:
            for b in reader.blocks():
                out.streams.setdefault(b.stream, StreamStats()).add(int(b.t_ns[0]), int(b.t_ns[-1]), len(b))
            out.events = len(reader.events)
            out.outage_ns = sum(e.duration_ns for e in reader.events if e.kind in OUTAGE_KINDS)
    except (OSError, FormatError):
        pass  # not even a header: nothing in it
    return out


def _event(d: dict[str, Any]) -> Event:
    """A client event (dict) as a file's event record."""
    detail = {k: v for k, v in d.items() if k not in ("kind", "t_ns", "end_ns", "text", "detail", "streaming")}
    detail.update(d.get("detail") or {})
    return Event(int(d["t_ns"]), d["kind"], end_ns=d.get("end_ns"), text=d.get("text", ""), detail=detail)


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
        rates: Mapping[str, float | None] | None = None,
    ) -> None:
        seq_source = str(header.config.get("seq_source", "driver"))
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
        for name in header.streams:  # every stream is reported, also one that never gave a sample
            rate = (rates or {}).get(name) or stream(name).rate_hz
            self.summary.counts[name] = StreamCount(rate_hz=rate, gaps=tracker_for(rate, seq_source))
        self.stop_late_noted = False  # the files have their stop_late event
        self.reserve = DiskReserve(data_dir, header.client_id)
        self.writers = []
        try:
            for path in self.paths.values():
                # flushed by the client's writer thread (tick), not by a thread of each file's own
                self.writers.append(open_writer(path, header, background_flush=False))
        except (OSError, FormatError) as exc:
            self._abandon(f"cannot create recording files: {exc}")
            raise RecorderError(f"cannot create recording files in {folder}: {exc}") from exc
        self.start_client_ns: int | None = None  # the cut window, client clock
        self.stop_client_ns: int | None = None
        self._stop_known_ns: int | None = None  # when the stop was scheduled, client clock
        self.error = ""
        # Samples that came before the start was scheduled, kept for START_HOLD_NS: a start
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
        if self._stop_known_ns is None:
            self._stop_known_ns = self.clock()
            for c in list(self.summary.counts.values()):  # one step: the writer may add a stream meanwhile
                if c.last_t_ns is not None:
                    self._note_past_stop(c.last_t_ns)

    def _note_past_stop(self, last_written_ns: int) -> None:
        """A sample stamped ``last_written_ns`` is in the files: past the stop, the stop came late.

        Called by the writer after each block and by :meth:`schedule_stop` (a stop takes no lock
        that a write holds: between them, one of the two sees the other's write)."""
        stop = self.stop_client_ns
        if stop is None or last_written_ns < stop or self.summary.stop_late_ns:
            return
        known = self._stop_known_ns if self._stop_known_ns is not None else self.clock()
        self.summary.stop_late_ns = max(1, known - stop)

    @property
    def open(self) -> bool:
        return not self.summary.closed

    def started(self, now_ns: int | None = None) -> bool:
        now = self.clock() if now_ns is None else now_ns
        return self.start_client_ns is not None and now >= self.start_client_ns

    def due(self, grace_ns: int, now_ns: int | None = None) -> bool:
        """True once the stop time plus ``grace_ns`` (late samples in flight) has passed.

        A stop scheduled at an instant already past (the replay ends its runs at the last
        scheduled record) gives the samples still in flight their grace from when it came."""
        now = self.clock() if now_ns is None else now_ns
        return self.stop_client_ns is not None and now >= self.close_after_ns(grace_ns)

    def close_after_ns(self, grace_ns: int) -> int:
        """The client-clock instant from which the run may close (its stop must be scheduled)."""
        if self.stop_client_ns is None:
            raise RecorderError("the run's stop is not scheduled")
        return max(self.stop_client_ns, self._stop_known_ns or 0) + grace_ns

    # -- data ----------------------------------------------------------------
    def write_blocks(self, blocks: list[FrameBlock]) -> None:
        """Write the part of each block inside the window; a write error closes the run.

        Before the start is scheduled, the blocks of the last :data:`START_HOLD_NS` are held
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
            for w in self.writers:
                try:
                    w.write_block(cut)
                except (OSError, FormatError) as exc:
                    self._fail(exc, w)
                    return
            c = self.summary.counts.get(cut.stream)
            if c is None:
                rate = stream(cut.stream).rate_hz
                c = self.summary.counts[cut.stream] = StreamCount(rate_hz=rate, gaps=GapTracker(int(1e9 / rate)))
            c.gaps.add(cut.t_ns, cut.seq)
            if c.first_t_ns is None:
                c.first_t_ns = int(cut.t_ns[0])
            c.last_t_ns = int(cut.t_ns[-1])
            c.count += len(cut)
            self._note_past_stop(c.last_t_ns)

    def add_outage(self, event: dict[str, Any]) -> None:
        """A device event of this run: ``device_lost`` opens an outage, ``device_reconnected`` ends it,
        ``device_refused`` (another unit answered) is kept with the open outage's record."""
        if not self.open:
            return
        kind = event.get("kind")
        if kind == SOURCE_MARKER:  # a source's marker (an LSL markers stream): an event of the run's window
            t = int(event["t_ns"])
            if self.start_client_ns is not None and t >= self.start_client_ns and (
                    self.stop_client_ns is None or t < self.stop_client_ns):
                self.add_event(_event(event))
            return
        if kind == DEVICE_RECONNECTED:
            for o in reversed(self.summary.outages):
                if o["kind"] == DEVICE_LOST and o.get("end_ns") is None:
                    o["end_ns"] = int(event["t_ns"])
                    o["lost_ns"] = self._lost(o["t_ns"], o["end_ns"])
                    self.add_event(_event(o))  # the outage, with its missing interval, once it is known
                    break
            self.add_event(_event(event))
            return
        self.summary.outages.append({k: v for k, v in event.items() if k != "streaming"})
        if kind != DEVICE_LOST:  # a refusal or a replacement is an instant: written now
            self.add_event(_event(event))

    def _lost(self, t0: int, t1: int | None) -> int:
        """The part of ``t0..t1`` inside the run's window (``t1`` None: until the stop)."""
        lo = max(t0, self.start_client_ns or t0)
        hi = t1 if t1 is not None else (self.stop_client_ns or self.clock())
        if self.stop_client_ns is not None:
            hi = min(hi, self.stop_client_ns)
        return max(0, hi - lo)

    def add_clock(self, record: ClockRecord) -> None:
        if not self.open:
            return
        for w in self.writers:
            try:
                w.add_clock(record)
            except (OSError, FormatError) as exc:
                self._fail(exc, w)
                return

    def add_event(self, event: Event) -> bool:
        """Write an event record (a note, a marker, an outage) into both files; False if they are closed."""
        if not self.open:
            return False
        for w in self.writers:
            try:
                w.add_event(event)
            except (OSError, FormatError) as exc:
                self._fail(exc, w)
                return False
        return True

    def flush(self) -> None:
        self._each("flush")

    def tick(self) -> None:
        """Hand to the OS what has waited in the files' buffers for about their flush interval
        (call it at least every quarter second: the files have no flushing threads of their own)."""
        self._each("flush_if_due")

    def _each(self, method: str) -> None:
        if not self.open:
            return
        for w in self.writers:
            try:
                getattr(w, method)()
            except (OSError, FormatError) as exc:
                self._fail(exc, w)
                return

    def _hold(self, blocks: list[FrameBlock]) -> None:
        self._held.extend(b for b in blocks if len(b))
        if self._held:
            newest = max(int(b.t_ns[-1]) for b in self._held)
            self._held = [b for b in self._held if int(b.t_ns[-1]) >= newest - START_HOLD_NS]

    def _cut(self, block: FrameBlock) -> FrameBlock | None:
        t = block.t_ns
        if not len(t):  # nothing to write, nor to count
            return None
        mask = t >= self.start_client_ns
        if self.stop_client_ns is not None:
            mask &= t < self.stop_client_ns
        if mask.all():
            return block
        if not mask.any():
            return None
        return block.take(np.flatnonzero(mask))  # a FrameBlock, or a camera's EncodedBlock

    # -- closing -------------------------------------------------------------
    def close(self, *, closed: str = "clean", reason: str = "", dropped: int = 0, parse_errors: int = 0,
              rejected: dict[str, int] | None = None) -> RunSummary:
        """Write both footers and close. Idempotent; a failing footer is reported, not raised."""
        if not self.open:
            return self.summary
        self.summary.dropped, self.summary.parse_errors = dropped, parse_errors
        self.summary.rejected = {k: v for k, v in (rejected or {}).items() if v}
        self._settle_outages()
        if not self.open:  # writing the outages failed the disk: closed as that
            return self.summary
        problems = []
        for w in self.writers:
            try:
                w.close(dropped=dropped, parse_errors=parse_errors, closed=closed, reason=reason,
                        rejected=self.summary.rejected)
            except (OSError, FormatError) as exc:
                problems.append(f"{os.path.basename(w.path)}: {exc}")
        self.reserve.release()
        self.summary.closed = closed
        self.summary.reason = "; ".join([reason] + problems if reason else problems)
        if problems and closed == "clean":
            self.summary.closed = "error"
        if problems:
            self._recount()
        return self.summary

    def _settle_outages(self) -> None:
        """Outages still open at the close last until the stop (written so: the device never came back)."""
        kept = []
        for o in self.summary.outages:
            if o["kind"] == DEVICE_LOST and o.get("end_ns") is None:
                o["lost_ns"] = self._lost(o["t_ns"], None)
                self.add_event(_event(o))
            if o["kind"] == DEVICE_LOST and not o.get("lost_ns") and o.get("end_ns") is not None \
                    and self.start_client_ns is not None and o["end_ns"] <= self.start_client_ns:
                continue  # over before the run started
            kept.append(o)
        self.summary.outages = kept

    def _fail(self, exc: Exception, failed=None) -> None:
        """A write failed: close both files saying why, and count what each really holds.

        The failed writer lost what it had buffered (the XML writer rolls back to its last
        whole line), so its footer is given the counts read back from the file; the other
        writer still writes what it buffered. Then both files are counted again: those
        counts, not the samples handed to the writers, are what the run reports.
        """
        err = getattr(exc, "errno", None) or getattr(exc.__cause__, "errno", None)
        state = "disk_full" if err in _DISK_ERRNOS else "error"
        what: dict[int | None, str] = {errno.ENOSPC: "disk full", errno.EFBIG: "file size limit reached",
                                       errno.EDQUOT: "disk quota exceeded"}
        self.error = f"write failed ({what.get(err, 'I/O error')}): {exc}"
        self.reserve.release()  # the room for both files' closing records
        if failed is not None:
            failed.drop_buffered()  # lost with the failed write: its footer counts what the file holds
        for w in self.writers:
            try:
                if w is not failed:  # the other file says why it ends here
                    w.add_event(Event(self.clock(), DISK_ERROR, text=self.error))
            except (OSError, FormatError):
                pass
        for w in self.writers:
            try:
                if w is failed:
                    held = count_samples(w.path)
                    w.footer.streams, w.footer.events, w.footer.outage_ns = held.streams, held.events, held.outage_ns
                w.close(closed=state, reason=self.error)
            except Exception:  # the disk that failed the write may fail the footer too
                pass
        self.summary.closed = state
        self.summary.reason = self.error
        self._recount()

    def _recount(self) -> None:
        """Counts from the files themselves (after a write error, when they may differ)."""
        per_file = {}
        for sfx, path in self.paths.items():
            per_file[f"{run_dir(self.summary.run)}/{os.path.basename(path)}"] = count_samples(path).streams
        self.summary.file_counts = {f: {n: s.count for n, s in c.items()} for f, c in per_file.items()}
        for name, c in self.summary.counts.items():
            least = min((fc.get(name, StreamStats()) for fc in per_file.values()), key=lambda s: s.count)
            c.count, c.first_t_ns, c.last_t_ns = least.count, least.first_t_ns, least.last_t_ns

    def _abandon(self, reason: str) -> None:
        """A prepare that failed leaves no file behind (not even an empty one)."""
        self.reserve.release()
        for w in self.writers:
            try:
                w.close(closed="error", reason=reason)
            except Exception:
                pass
        for p in self.paths.values():
            try:
                os.remove(p)
            except OSError:
                pass
        try:
            os.rmdir(os.path.dirname(self.paths[".xml"]))  # only if empty
        except OSError:
            pass
