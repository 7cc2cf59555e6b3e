"""Load a whole session folder: every run, every client's recording.

Layout (what the coordinator's collection produces)::

    DIR/<session>/run-<NNN>/<client>.xml
    DIR/<session>/run-<NNN>/<client>.mcap

Clients record both formats of the same frames. When both files of a client
exist, the MCAP one is loaded (``prefer="mcap"``): it is indexed and its chunks
carry CRCs, so it imports faster and damage is detected exactly; the other
file is listed in ``Run.alternates``. A camera's recording (encoded frames, told by
content) is not a recording of samples: it goes to ``Run.cameras``, its frames read
lazily (:func:`importers.frames.load_camera`; ``Run.frames(client)``: its streams). Other files
and folders are ignored.
"""

from __future__ import annotations

import os
from collections.abc import Iterator
from dataclasses import dataclass, field

from acq_common.errors import FormatError
from acq_common.extras import import_extra
from acq_common.folders import find_runs
from acq_common.folders import run_dir as _run_dir
from formats import FORMATS
from formats.recording import Recording

from .experiment import Note, RunInfo, file_notes, run_infos, select, table
from .frames import CameraRecording, load_camera
from .labels import Label
from .loading import load

_SUFFIXES = {sfx: name for name, (_, _, _, sfx) in FORMATS.items()}


@dataclass
class Run:
    """One numbered run: ``clients`` maps client id -> :class:`Recording`.

    ``name`` is the name the run was started with (``run start --name``; the
    folder name ``run-NNN`` when it had none); the experiment's side of the run
    (task, condition, participant, repetition, notes, markers, labels, the
    coordinator's verdict, the operator's outcome) comes from ``info``.
    """

    number: int
    path: str
    clients: dict[str, Recording] = field(default_factory=dict)
    alternates: dict[str, str] = field(default_factory=dict)  # client -> path of the file not loaded
    info: RunInfo = field(kw_only=True)
    cameras: dict[str, CameraRecording] = field(default_factory=dict)  # client id -> its frames, read lazily

    @property
    def name(self) -> str:
        return self.info.name

    @property
    def dir(self) -> str:
        """The run's folder name, ``run-NNN``."""
        return os.path.basename(self.path)

    @property
    def meta(self) -> dict:
        return self.info.meta

    @property
    def task(self) -> str | None:
        return self.info.task

    @property
    def condition(self) -> str | None:
        return self.info.condition

    @property
    def participant(self) -> str | None:
        return self.info.participant

    @property
    def repetition(self) -> int | None:
        return self.info.repetition

    @property
    def notes(self) -> list[Note]:
        """Notes (``t_ns`` on the coordinator clock, ``text``)."""
        return self.info.notes

    @property
    def markers(self) -> list[Note]:
        return self.info.markers

    @property
    def labels(self) -> list[Label]:
        """Post-hoc labelled intervals (``handle label``), coordinator timebase."""
        return self.info.labels

    @property
    def verdict(self):
        """The coordinator's coverage verdict of the run, ``complete`` or ``incomplete`` (None when the
        manifest has none); its reasons are ``verdict_reasons``."""
        return self.info.verdict

    @property
    def verdict_reasons(self) -> list[str]:
        return self.info.verdict_reasons

    @property
    def outcome(self) -> str | None:
        """The operator's verdict when stepping through a protocol: kept, redo, discarded (None: not asked)."""
        return self.info.outcome

    @property
    def kept(self) -> bool:
        return self.info.kept

    def frames(self, client: str):
        """A camera client's frame streams (stream -> :class:`importers.frames.FrameSeries`)."""
        if client not in self.cameras:
            raise KeyError(f"{self.name} has no camera client {client!r}; cameras: {', '.join(self.cameras) or 'none'}")
        return self.cameras[client].streams

    def __repr__(self) -> str:
        cams = f", cameras={sorted(self.cameras)}" if self.cameras else ""
        return f"Run({self.number}, {self.name!r}, clients={sorted(self.clients)}{cams})"

    def __getitem__(self, client: str) -> Recording:
        try:
            return self.clients[client]
        except KeyError:
            raise KeyError(f"{self.name} has no client {client!r}; clients: {', '.join(self.clients) or 'none'}") from None

    def __iter__(self) -> Iterator[str]:
        return iter(self.clients)

    def __len__(self) -> int:
        return len(self.clients)


@dataclass
class Session:
    """All recordings of one session: ``runs`` maps run number -> :class:`Run`."""

    name: str
    path: str
    runs: dict[int, Run] = field(default_factory=dict)

    def __repr__(self) -> str:
        return f"Session({self.name!r}, runs={sorted(self.runs)}, clients={self.clients})"

    def __getitem__(self, number: int) -> Run:
        try:
            return self.runs[number]
        except KeyError:
            raise KeyError(f"session {self.name} has no run {number}; runs: {sorted(self.runs)}") from None

    def __iter__(self) -> Iterator[Run]:
        return iter(self.runs[n] for n in sorted(self.runs))

    def __len__(self) -> int:
        return len(self.runs)

    @property
    def clients(self) -> list[str]:
        """Every client id seen in any run, sorted."""
        return sorted({c for run in self.runs.values() for c in run.clients})

    def cameras_left_out(self, export: str) -> str:
        """What an export of the samples says of the session's camera recordings ('' when there are none)."""
        names = [f"{run.dir}/{client}" for run in self for client in sorted(run.cameras)]
        if not names:
            return ""
        return (f"{self.path}: camera recordings are not part of the {export} export (their frames stay in the "
                f"session folder): {', '.join(names)}")

    def recordings(self) -> Iterator[tuple[int, str, Recording]]:
        """``(run number, client id, recording)`` for every recording, in run order."""
        for run in self:
            for client in sorted(run.clients):
                yield run.number, client, run.clients[client]

    def select(self, *, condition=None, task=None, participant=None, kept_only: bool = True) -> list[Run]:
        """The runs of a condition (task, participant): one value or a list each; ``kept_only`` leaves out
        runs the operator had redone or discarded."""
        return select(list(self), condition=condition, task=task, participant=participant, kept_only=kept_only)

    def table(self):
        """One row per run: name, task, condition, participant, repetition, outcome, verdict, counts of notes,
        markers and labels, folder (a pandas DataFrame)."""
        return table([r.info for r in self], self.path)

    @property
    def problems(self) -> list[str]:
        """What non-strict loading skipped, each line prefixed ``run-NNN/client:``."""
        files: list[tuple[str, Recording | CameraRecording]] = []
        for run in self:
            files += [*run.clients.items(), *run.cameras.items()]
        return [f"{os.path.basename(os.path.dirname(rec.path))}/{client}: {p}" for client, rec in files
                for p in rec.problems]

    def summary(self):
        """A DataFrame with one row per (run, client, stream): samples, time span, effective rate."""
        pd = import_extra("pandas", "the session summary")

        rows = []
        for number, client, rec in self.recordings():
            for name, s in rec.streams.items():
                span = (int(s.t_ns[-1]) - int(s.t_ns[0])) / 1e9 if len(s) > 1 else 0.0
                rows.append({"run": number, "client": client, "device": rec.device, "stream": name,
                             "format": rec.format, "samples": len(s), "duration_s": span,
                             "rate_hz": (len(s) - 1) / span if span > 0 else float("nan"),
                             "problems": len(rec.problems)})
        return pd.DataFrame(rows, columns=["run", "client", "device", "stream", "format", "samples",
                                           "duration_s", "rate_hz", "problems"])



FILE_KINDS = ("samples", "frames", "all")


def pick_files(run_dir: str, prefer: str = "mcap", *, kind: str = "samples") -> tuple[dict[str, str], dict[str, str]]:
    """Client id -> file to load, and client id -> the other-format file left out.

    ``kind`` chooses the clients: ``samples`` (recordings of samples, what :func:`importers.load`
    reads), ``frames`` (cameras' recordings, :func:`importers.frames.load_camera`) or ``all``.
    """
    from formats.camera.files import sniff

    if kind not in FILE_KINDS:
        raise ValueError(f"kind must be one of {', '.join(FILE_KINDS)}, not {kind!r}")
    by_client: dict[str, dict[str, str]] = {}
    for entry in sorted(os.listdir(run_dir)):
        stem, suffix = os.path.splitext(entry)
        path = os.path.join(run_dir, entry)
        if suffix.lower() in _SUFFIXES and os.path.isfile(path):
            by_client.setdefault(stem, {})[_SUFFIXES[suffix.lower()]] = path
    chosen, alternates = {}, {}
    for client, files in by_client.items():
        fmt = prefer if prefer in files else next(iter(files))
        if kind != "all" and (sniff(files[fmt]) is not None) != (kind == "frames"):
            continue
        chosen[client] = files[fmt]
        alternates.update({client: p for f, p in files.items() if f != fmt})
    return chosen, alternates


def load_session(folder: str | os.PathLike, *, strict: bool = True, prefer: str = "mcap") -> Session:
    """Load every recording of a session folder into a :class:`Session`.

    ``prefer`` picks the format when a client has both files (``"mcap"`` or
    ``"xml"``). ``strict`` is passed to :func:`importers.load` for every file:
    strict loading stops at the first damaged file with its error; non-strict
    loading keeps what is intact and lists the rest in ``Session.problems``. Cameras'
    recordings are in each run's ``cameras`` (client id -> frames by time).
    """
    folder = os.fspath(folder)
    if prefer not in FORMATS:
        raise ValueError(f"prefer must be one of {', '.join(FORMATS)}, not {prefer!r}")
    if not os.path.isdir(folder):
        raise FormatError(f"{folder}: not a session folder (no such folder)")
    runs = find_runs(folder)
    if not runs:
        raise FormatError(f"{folder}: no run-<NNN> folders in this session folder")
    session = Session(name=os.path.basename(os.path.normpath(folder)), path=folder)
    infos = run_infos(folder)
    for number, run_dir in runs.items():
        chosen, alternates = pick_files(run_dir, prefer)
        run = Run(number=number, path=run_dir, alternates=alternates, info=infos.get(number) or unlisted_info(number))
        for client, path in chosen.items():
            run.clients[client] = load(path, strict=strict)
        cameras, camera_alternates = pick_files(run_dir, prefer, kind="frames")
        for client, path in cameras.items():
            run.cameras[client] = load_camera(path, strict=strict)
        run.alternates.update(camera_alternates)
        _meta_from_headers(run)
        _notes_from_files(run)
        session.runs[number] = run
    return session


def unlisted_info(number: int) -> RunInfo:
    """The experiment's side of a run no manifest lists: named after its folder, ``run-NNN``."""
    return RunInfo(number=number, dir=_run_dir(number), name=_run_dir(number))


def _notes_from_files(run: Run) -> None:
    """Without a manifest record of the run, its notes and markers are the files' note events."""
    if run.info.state or run.info.notes or run.info.markers:
        return
    notes = file_notes(run.clients)
    run.info.notes = [n for n in notes if n.kind == "note"]
    run.info.markers = [n for n in notes if n.kind == "marker"]


def _meta_from_headers(run: Run) -> None:
    """Without a manifest, the run's experiment metadata is taken from its files' headers."""
    for rec in run.clients.values():
        config = rec.header.config or {}
        if run.info.name == run.dir and config.get("run_name"):
            run.info.name = config["run_name"]
        meta = config.get("experiment")
        if not run.info.meta and isinstance(meta, dict) and meta:
            run.info.meta = dict(meta)
