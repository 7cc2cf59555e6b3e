"""Whole datasets at once: convert or load many recordings on every core, or on a Dask cluster.

A dataset is given as recording files, session folders (``<session>/run-NNN/``)
or study folders holding session folders, in any mix::

    jobs = find_recordings(["study/"])                  # every session of the study
    outcomes = convert_many(jobs, "out/", "parquet")    # one process per core
    outcomes = convert_many(jobs, "out/", "mcap", scheduler="tcp://10.0.0.5:8786")  # a Dask cluster
    sessions = load_sessions(["study/s1", "study/s2"], workers=4)

Each recording is one task, so the work spreads over processes (or Dask
workers) and the results come back as each finishes, with a progress bar over
files. One recording's failure is reported with its name and does not stop the
others. ``workers=1`` without a scheduler does everything in this process, in
order: the serial reference the parallel runs are checked against.
"""

from __future__ import annotations

import multiprocessing
import os
import sys
from collections.abc import Callable, Iterable, Iterator
from concurrent.futures import ProcessPoolExecutor, as_completed
from dataclasses import dataclass, field
from typing import Any

from acq_common.errors import CorruptRecordingError, FormatError, HandleError
from acq_common.extras import import_extra
from acq_common.folders import find_runs
from formats import FORMATS
from formats.export import TABLE_FORMATS
from formats.recording import Recording

from .convert import convert
from .frames import load_camera
from .loading import load
from .session import Run, Session, pick_files, unlisted_info


@dataclass(frozen=True)
class RecordingJob:
    """One recording of a dataset: its file and its name relative to the dataset (``s1/run-001/glove.mcap``)."""

    src: str
    rel: str


@dataclass
class Outcome:
    """What became of one recording: the output written, or the error that stopped it."""

    job: RecordingJob
    output: str = ""
    samples: int = 0
    problems: list[str] = field(default_factory=list)
    error: str = ""
    damaged: bool = False  # the error is damage in the source (--no-strict would keep what is intact)

    @property
    def ok(self) -> bool:
        return not self.error


def find_recordings(inputs: Iterable[str | os.PathLike], *, prefer: str = "mcap") -> list[RecordingJob]:
    """Every recording named by ``inputs``: files, session folders or folders of sessions.

    In a session, one file per client and run is taken (``prefer`` picks the
    format when a client has both, as :func:`importers.load_session` does).
    Raises :class:`FormatError` for an input that is neither, or holds no recording.
    """
    jobs: list[RecordingJob] = []
    for item in inputs:
        path = os.fspath(item)
        if os.path.isfile(path):
            jobs.append(RecordingJob(path, os.path.basename(path)))
        elif os.path.isdir(path):
            found = _folder_recordings(path, prefer)
            if not found:
                raise FormatError(f"{path}: no recordings (expected a session folder with run-NNN folders, "
                                  "or a folder of session folders)")
            jobs.extend(found)
        else:
            raise FormatError(f"{path}: no such file or folder")
    rels = [j.rel for j in jobs]
    dup = sorted({r for r in rels if rels.count(r) > 1})
    if dup:
        raise FormatError(f"two inputs give the same recording name: {', '.join(dup[:5])} (convert them separately)")
    return jobs


def _folder_recordings(folder: str, prefer: str) -> list[RecordingJob]:
    folder = os.path.normpath(folder)
    if find_runs(folder):
        return _session_recordings(folder, prefer)
    out: list[RecordingJob] = []
    for entry in sorted(os.listdir(folder)):
        sub = os.path.join(folder, entry)
        if os.path.isdir(sub) and find_runs(sub):
            out.extend(_session_recordings(sub, prefer))
    return out


def _session_recordings(session_dir: str, prefer: str) -> list[RecordingJob]:
    name = os.path.basename(session_dir)
    out = []
    for _, run_dir in sorted(find_runs(session_dir).items()):
        chosen, _ = pick_files(run_dir, prefer)
        for client in sorted(chosen):
            src = chosen[client]
            out.append(RecordingJob(src, "/".join((name, os.path.basename(run_dir), os.path.basename(src)))))
    return out


def output_path(out_dir: str, job: RecordingJob, fmt: str) -> str:
    """Where ``job`` goes in ``out_dir``: the same relative name, with the target format's suffix."""
    stem = os.path.splitext(job.rel)[0]
    suffix = FORMATS[fmt][3] if fmt in FORMATS else f".{fmt}"
    return os.path.join(out_dir, *stem.split("/")) + suffix


# -- the tasks (module level, so process pools and Dask workers can import them) --------
def convert_task(job: RecordingJob, output: str, fmt: str, strict: bool, force: bool) -> Outcome:
    """Convert one recording; errors come back in the outcome, not as exceptions."""
    try:
        os.makedirs(os.path.dirname(output) or ".", exist_ok=True)
        res = convert(job.src, output, fmt, strict=strict, force=force, progress=False)
    except CorruptRecordingError as exc:
        return Outcome(job, output, error=str(exc), damaged=True)
    except (HandleError, OSError) as exc:
        return Outcome(job, output, error=str(exc))
    return Outcome(job, output, samples=res.samples, problems=list(res.problems))


def load_task(path: str, strict: bool) -> Recording:
    return load(path, strict=strict)


# -- running many tasks ------------------------------------------------------------------
def default_workers() -> int:
    """Every core this process may run on."""
    try:
        return len(os.sched_getaffinity(0))
    except AttributeError:
        return os.cpu_count() or 1


def run_tasks(fn: Callable[..., Any], args: list[tuple], *, workers: int | None = None, scheduler: str | None = None,
              progress: bool | None = None, desc: str = "recordings") -> Iterator[tuple[int, Any]]:
    """``(index, fn(*args[index]))`` for every task, in the order they finish.

    On a Dask cluster when ``scheduler`` is its address, else on a pool of
    ``workers`` processes (default: every core); ``workers=1`` runs them here,
    in order. A progress bar over tasks goes to stderr (``progress=None``: when
    it is a terminal). An exception of ``fn`` is raised here.
    """
    from tqdm import tqdm

    enabled = sys.stderr.isatty() if progress is None else progress
    with tqdm(total=len(args), unit="file", desc=desc, file=sys.stderr, disable=not enabled, leave=False) as bar:
        for i, result in _dispatch(fn, args, workers, scheduler):
            bar.update(1)
            yield i, result


def _dispatch(fn, args, workers, scheduler) -> Iterator[tuple[int, Any]]:
    if scheduler:
        yield from _on_dask(fn, args, scheduler)
        return
    workers = workers or default_workers()
    if workers < 1:
        raise ValueError(f"workers must be at least 1, not {workers}")
    if workers == 1 or len(args) <= 1:
        for i, a in enumerate(args):
            yield i, fn(*a)
        return
    # forkserver: a clean process to fork workers from, whatever threads this one runs
    ctx = multiprocessing.get_context("forkserver")
    ctx.set_forkserver_preload([fn.__module__])  # imported once in the server, not in every worker
    with ProcessPoolExecutor(max_workers=min(workers, len(args)), mp_context=ctx) as pool:
        futures = {pool.submit(fn, *a): i for i, a in enumerate(args)}
        try:
            for fut in as_completed(futures):
                yield futures[fut], fut.result()
        finally:
            for fut in futures:
                fut.cancel()


def _on_dask(fn, args, scheduler: str) -> Iterator[tuple[int, Any]]:
    import_extra("distributed", "batch processing on dask")
    from distributed import Client
    from distributed import as_completed as dask_completed

    try:
        client = Client(scheduler, timeout="10s")
    except (OSError, TimeoutError) as exc:
        raise HandleError(f"cannot reach the Dask scheduler at {scheduler}: {exc}") from exc
    with client:
        futures = [client.submit(fn, *a, pure=False) for a in args]
        index = {f.key: i for i, f in enumerate(futures)}
        try:
            for fut in dask_completed(futures):
                yield index[fut.key], fut.result()
        finally:
            client.cancel(futures)


# -- the dataset operations ------------------------------------------------------------
def convert_many(jobs: list[RecordingJob], out_dir: str | os.PathLike, fmt: str, *, strict: bool = True,
                 force: bool = False, workers: int | None = None, scheduler: str | None = None,
                 progress: bool | None = None) -> list[Outcome]:
    """Convert every recording of ``jobs`` into ``out_dir`` (same relative layout) in ``fmt``.

    Returns one :class:`Outcome` per job, in the order of ``jobs``; the output
    of each is written to ``.part`` and renamed when complete, as
    :func:`importers.convert.convert` does.
    """
    if fmt not in FORMATS and fmt not in TABLE_FORMATS:
        raise FormatError(f"unknown output format {fmt!r}")
    out_dir = os.fspath(out_dir)
    if os.path.isfile(out_dir):
        raise FormatError(f"{out_dir}: is a file; converting several recordings needs an output folder")
    args = [(j, output_path(out_dir, j, fmt), fmt, strict, force) for j in jobs]
    outcomes: list[Outcome | None] = [None] * len(jobs)
    for i, outcome in run_tasks(convert_task, args, workers=workers, scheduler=scheduler, progress=progress,
                                desc=f"convert to {fmt}"):
        outcomes[i] = outcome
    return [o for o in outcomes if o is not None]


def load_many(paths: list[str], *, strict: bool = True, workers: int | None = None, scheduler: str | None = None,
              progress: bool | None = None) -> list[Recording]:
    """Load every file of ``paths`` (in that order), in parallel; the first failure is raised."""
    out: list[Recording | None] = [None] * len(paths)
    for i, rec in run_tasks(load_task, [(p, strict) for p in paths], workers=workers, scheduler=scheduler,
                            progress=progress, desc="load"):
        out[i] = rec
    return out  # type: ignore[return-value]


def load_sessions(folders: Iterable[str | os.PathLike], *, strict: bool = True, prefer: str = "mcap",
                  workers: int | None = None, scheduler: str | None = None,
                  progress: bool | None = None) -> list[Session]:
    """Load several session folders (or one study folder's sessions) with every recording loaded in parallel.

    The same :class:`Session` objects as :func:`importers.load_session` gives
    one by one, in the order of ``folders`` (a study folder stands for its
    sessions, sorted by name).
    """
    sessions: list[Session] = []
    paths: list[str] = []
    slots: list[tuple[Run, str]] = []
    for folder in _session_dirs(folders):
        session = Session(name=os.path.basename(folder), path=folder)
        for number, run_dir in find_runs(folder).items():
            chosen, alternates = pick_files(run_dir, prefer)
            run = session.runs[number] = Run(number=number, path=run_dir, alternates=alternates,
                                             info=unlisted_info(number))
            cameras, camera_alternates = pick_files(run_dir, prefer, kind="frames")
            run.cameras.update({c: load_camera(p, strict=strict) for c, p in cameras.items()})
            run.alternates.update(camera_alternates)
            for client, path in chosen.items():
                paths.append(path)
                slots.append((run, client))
        sessions.append(session)
    for (run, client), rec in zip(slots, load_many(paths, strict=strict, workers=workers, scheduler=scheduler,
                                                   progress=progress)):
        run.clients[client] = rec
    return sessions


def _session_dirs(folders: Iterable[str | os.PathLike]) -> list[str]:
    out = []
    for item in folders:
        folder = os.path.normpath(os.fspath(item))
        if not os.path.isdir(folder):
            raise FormatError(f"{folder}: not a session folder (no such folder)")
        if find_runs(folder):
            out.append(folder)
            continue
        subs = [os.path.join(folder, e) for e in sorted(os.listdir(folder))]
        found = [s for s in subs if os.path.isdir(s) and find_runs(s)]
        if not found:
            raise FormatError(f"{folder}: no run-<NNN> folders, and no session folders holding them")
        out.extend(found)
    return out
