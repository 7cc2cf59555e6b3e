"""What a session's runs were: experiment metadata, notes, markers, labels, verdicts.

Read from the session's ``session.json`` (the coordinator's manifest), each
run's ``labels.json`` (:mod:`importers.labels`) and, for notes and markers,
the event records of the run's files. :func:`run_infos` needs no recording
loaded, so :func:`session_table` is quick on any session; :func:`load_session`
attaches the same :class:`RunInfo` to each loaded run.

A session without a manifest (files copied by hand) still gets its runs'
experiment metadata from the files' headers (``config["experiment"]``).
"""

from __future__ import annotations

import json
import os
from dataclasses import dataclass, field
from typing import Any

from acq_common.errors import FormatError
from acq_common.extras import import_extra
from acq_common.folders import MANIFEST, find_runs, run_dir
from formats.coverage import run_record_verdict

from .align import AlignmentError, fit_clock
from .labels import Label, read_labels


@dataclass(frozen=True)
class Note:
    """A note or marker on the coordinator timebase (``t_ns``), and where it was read."""

    t_ns: int
    text: str
    kind: str = "note"  # note | marker
    source: str = "session.json"


@dataclass
class RunInfo:
    """One run as the experiment knows it (everything but the samples)."""

    number: int
    dir: str
    name: str = ""
    meta: dict[str, Any] = field(default_factory=dict)
    notes: list[Note] = field(default_factory=list)
    markers: list[Note] = field(default_factory=list)
    labels: list[Label] = field(default_factory=list)
    verdict: Any = None  # the coordinator's coverage verdict: "complete" | "incomplete" (None: none recorded)
    verdict_reasons: list[str] = field(default_factory=list)
    outcome: str | None = None
    outcome_reason: str = ""
    start_ns: int | None = None
    stop_ns: int | None = None
    state: str = ""

    @property
    def task(self) -> str | None:
        return self.meta.get("task")

    @property
    def condition(self) -> str | None:
        return self.meta.get("condition")

    @property
    def participant(self) -> str | None:
        return self.meta.get("participant")

    @property
    def repetition(self) -> int | None:
        return self.meta.get("repetition")

    @property
    def kept(self) -> bool:
        """False when the operator had it redone or discarded it."""
        return self.outcome not in ("redo", "discarded", "interrupted")


def read_manifest(folder: str) -> dict[str, Any] | None:
    """The session's ``session.json``, or None when there is none."""
    path = os.path.join(folder, MANIFEST)
    if not os.path.exists(path):
        return None
    try:
        with open(path, encoding="utf-8") as f:
            doc = json.load(f)
    except (OSError, json.JSONDecodeError) as exc:
        raise FormatError(f"{path}: cannot read the session manifest: {exc}") from exc
    if not isinstance(doc, dict) or doc.get("format") != "handle-session":
        raise FormatError(f"{path}: not a handle session manifest")
    return doc


def run_infos(folder: str) -> dict[int, RunInfo]:
    """Run number -> :class:`RunInfo` for every run folder (and every run the manifest knows)."""
    doc = read_manifest(folder) or {}
    records = {r["number"]: r for r in doc.get("runs", []) if isinstance(r, dict) and "number" in r}
    numbers = sorted(set(find_runs(folder)) | set(records))
    return {n: _info(folder, n, records.get(n)) for n in numbers}


def _info(folder: str, number: int, rec: dict[str, Any] | None) -> RunInfo:
    rec = rec or {}
    verdict, reasons = run_record_verdict(rec)
    notes = [_note(n) for n in rec.get("notes", []) if isinstance(n, dict)]
    outcome = rec.get("outcome") or {}
    info = RunInfo(
        number=number, dir=run_dir(number), name=rec.get("name") or run_dir(number),
        meta=dict(rec.get("experiment") or {}), notes=[n for n in notes if n.kind == "note"],
        markers=[n for n in notes if n.kind == "marker"],
        labels=read_labels(folder, number) if os.path.isdir(os.path.join(folder, run_dir(number))) else [],
        verdict=verdict, verdict_reasons=reasons, outcome=outcome.get("outcome"), outcome_reason=outcome.get("reason", ""),
        start_ns=rec.get("scheduled_start_ns"), stop_ns=rec.get("scheduled_stop_ns"), state=rec.get("state", ""))
    return info


def _note(d: dict[str, Any]) -> Note:
    return Note(t_ns=int(d.get("t_ns", 0)), text=str(d.get("text", "")), kind=d.get("kind", "note"))


def file_notes(recordings: dict) -> list[Note]:
    """The note and marker events of a run's files (client id -> Recording), on the coordinator timebase.

    Each client wrote the same note at its own clock's instant; each is mapped
    back with the recording's clock fit (:func:`importers.align.fit_clock`), and
    the copies of one note are merged (the median of their mapped instants).
    """
    groups: dict[tuple, list[tuple[float, str]]] = {}
    for cid in sorted(recordings):
        rec = recordings[cid]
        events = [e for e in getattr(rec, "events", []) if e.kind in ("note", "marker")]
        if not events:
            continue
        try:
            fit = fit_clock(rec.clock)
        except AlignmentError:
            fit = None
        for e in events:
            t = e.t_ns if fit is None else e.t_ns + fit.offset_ns + fit.drift * (e.t_ns - fit.t_ref_ns)
            key = (e.kind, e.text, (e.detail or {}).get("coordinator_ns"))
            groups.setdefault(key, []).append((t, cid))
    out = []
    for (kind, text, _), hits in groups.items():
        times = sorted(t for t, _ in hits)
        out.append(Note(t_ns=int(round(times[len(times) // 2])), text=text, kind=kind,
                        source="file " + ",".join(c for _, c in hits)))
    return sorted(out, key=lambda n: n.t_ns)


def select(infos, *, condition=None, task=None, participant=None, kept_only: bool = True) -> list:
    """The runs (anything with a :class:`RunInfo`'s attributes) matching every filter given.

    A filter is one value or a list of values; ``kept_only`` leaves out runs the
    operator had redone or discarded.
    """
    def ok(value, wanted):
        return wanted is None or value in ([wanted] if isinstance(wanted, (str, int)) else list(wanted))
    return [r for r in infos if ok(r.condition, condition) and ok(r.task, task) and ok(r.participant, participant)
            and (r.kept or not kept_only)]


TABLE_COLUMNS = ["run", "name", "task", "condition", "participant", "repetition", "attempt", "outcome", "verdict",
                 "start_ns", "stop_ns", "duration_s", "notes", "markers", "labels", "path"]


def table(infos, folder: str):
    """A DataFrame with one row per run (:data:`TABLE_COLUMNS`)."""
    pd = import_extra("pandas", "the run table")

    rows = []
    for r in infos:
        dur = (r.stop_ns - r.start_ns) / 1e9 if r.start_ns and r.stop_ns else float("nan")
        verdict = r.verdict.get("verdict", r.verdict.get("state")) if isinstance(r.verdict, dict) else r.verdict
        rows.append({"run": r.number, "name": r.name, "task": r.task, "condition": r.condition,
                     "participant": r.participant, "repetition": r.repetition, "attempt": r.meta.get("attempt"),
                     "outcome": r.outcome, "verdict": verdict, "start_ns": r.start_ns, "stop_ns": r.stop_ns,
                     "duration_s": dur, "notes": len(r.notes), "markers": len(r.markers), "labels": len(r.labels),
                     "path": os.path.join(folder, r.dir)})
    return pd.DataFrame(rows, columns=TABLE_COLUMNS)


def session_table(folder: str | os.PathLike, *, condition=None, task=None, participant=None,
                  kept_only: bool = False):
    """The session's runs as a DataFrame, without loading any recording (filters as :func:`select`)."""
    folder = os.fspath(folder)
    if not os.path.isdir(folder):
        raise FormatError(f"{folder}: not a session folder (no such folder)")
    infos = select(run_infos(folder).values(), condition=condition, task=task, participant=participant,
                   kept_only=kept_only)
    return table(infos, folder)
