"""Export a collected session to NWB (Neurodata Without Borders, HDF5), with its experiment.

One NWB file per session (``pynwb``):

- ``session_start_time``: the first run's scheduled start (coordinator clock);
  every time in the file is seconds from it, on the coordinator timebase (each
  recording is mapped onto it with its clock records, ``importers.align``);
- ``subject``: the participant of the runs' experiment metadata (pseudonymous id,
  species *Homo sapiens*, ``sex`` and ``age`` as given, else unknown: ``U`` and
  the open range ``P0D/``); a session without a participant gets the subject
  ``unknown``, one with several ``multiple`` (listed in its description); each
  unknown is a warning on stderr (an NWB file has one subject);
  ``experiment_description``: the protocol's name and title;
- ``trials``: one row per run, with ``run``, ``run_name``, ``task``, ``condition``,
  ``participant``, ``repetition``, ``outcome`` (the operator's), ``verdict``
  (the coordinator's coverage verdict) and ``verdict_reasons``;
- ``acquisition``: one ``TimeSeries`` per run, client and stream
  (``run001_tekscan_pressure``), samples as recorded, units and channel names
  from the stream catalog;
- ``notes`` and ``markers``: ``AnnotationSeries`` (time, text, run);
- ``labels``: a ``TimeIntervals`` table of the post-hoc and annotators' labels
  (label, run, by = the annotator, note; an instant label has
  ``stop_time == start_time``).

:func:`export_nwb` writes it; ``pynwb.validate`` and ``NWBHDF5IO`` read it back.
"""

from __future__ import annotations

import datetime as dt
import os
import sys
import uuid

import numpy as np

from acq_common.errors import FormatError
from acq_common.extras import import_extra

from .align import align_recording
from .experiment import read_manifest
from .session import load_session


def _seconds(t_ns, t0_ns: int):
    return (np.asarray(t_ns, dtype=np.int64) - t0_ns) / 1e9


def export_nwb(session_dir: str | os.PathLike, out: str | os.PathLike, *, strict: bool = True,
               sex: str | None = None, age: str | None = None) -> str:
    """Write ``session_dir`` as one NWB file ``out``; returns its path. ``sex`` (M, F, O, U) and ``age``
    (ISO 8601 duration, e.g. P27Y, or a range P20Y/P30Y) describe the subject; unknown when not given."""
    import_extra("pynwb", "the NWB export")
    from hdmf.backends.hdf5.h5_utils import H5DataIO
    from pynwb import NWBHDF5IO, NWBFile, TimeSeries
    from pynwb.epoch import TimeIntervals
    from pynwb.file import Subject
    from pynwb.misc import AnnotationSeries

    session_dir, out = os.fspath(session_dir), os.fspath(out)
    if os.path.exists(out):
        raise FormatError(f"{out}: already exists; an export never overwrites a file")
    folder = os.path.dirname(os.path.abspath(out))
    if not os.path.isdir(folder):
        raise FormatError(f"{out}: the folder {folder} does not exist; make it first, or export elsewhere")
    session = load_session(session_dir, strict=strict)
    if session.cameras_left_out("NWB"):
        _warn(session.cameras_left_out("NWB"))
    doc = read_manifest(session_dir) or {}
    runs = list(session)
    starts = [r.info.start_ns for r in runs if r.info.start_ns] or [
        int(s.t_ns[0]) for r in runs for rec in r.clients.values() for s in rec.streams.values() if len(s)]
    if not starts:
        raise FormatError(f"{session_dir}: no run has a start time or a sample; nothing to export")
    t0 = min(starts)
    protocol = doc.get("protocol") or {}
    participants = sorted({r.participant for r in runs if r.participant})
    nwb = NWBFile(
        session_description=protocol.get("title") or f"handle-acq session {session.name}",
        identifier=f"{session.name}-{uuid.uuid4()}", session_id=session.name,
        session_start_time=dt.datetime.fromtimestamp(t0 / 1e9, tz=dt.timezone.utc),
        experiment_description=(f"protocol {protocol['name']}: {protocol.get('title', '')}" if protocol
                                else "no experiment protocol"),
        keywords=["hand manipulation", "grasp", "handle-acq"],
        source_script="handle export-nwb (handle-acq)", source_script_file_name="importers/export_nwb.py",
        subject=_subject(Subject, participants, session_dir, sex, age),
    )
    for col, desc in (("run", "run number"), ("run_name", "run name"), ("task", "task"), ("condition", "condition"),
                      ("participant", "participant id"), ("repetition", "repetition"),
                      ("outcome", "operator's verdict (kept, redo, discarded)"),
                      ("verdict", "coordinator's coverage verdict"),
                      ("verdict_reasons", "why the run is incomplete (coordinator)")):
        nwb.add_trial_column(name=col, description=desc)
    for r in runs:
        t_start = r.info.start_ns or _first_sample(r) or t0
        t_stop = r.info.stop_ns or _last_sample(r) or t_start
        nwb.add_trial(start_time=(t_start - t0) / 1e9, stop_time=(max(t_start, t_stop) - t0) / 1e9,
                      run=r.number, run_name=r.name, task=r.task or "", condition=r.condition or "",
                      participant=r.participant or "", repetition=r.repetition or 0, outcome=r.outcome or "",
                      verdict=_verdict_text(r.verdict), verdict_reasons="; ".join(r.verdict_reasons))
        for cid, rec in sorted(r.clients.items()):
            aligned = align_recording(rec, missing="keep")
            for name, s in aligned.streams.items():
                if not len(s):
                    continue
                spec = s.spec
                nwb.add_acquisition(TimeSeries(
                    name=f"run{r.number:03d}_{cid}_{name.split('/', 1)[1]}",
                    data=H5DataIO(s.values, compression="gzip"), timestamps=_seconds(s.t_ns, t0),
                    unit=spec.units or "n/a", description=f"{name} of client {cid} ({rec.device}), run {r.number}; "
                    f"channels: {', '.join(spec.channels[:16])}{' ...' if len(spec.channels) > 16 else ''}",
                    comments=f"coordinator timebase ({'aligned' if aligned.clock_fit else 'not aligned: no clock records'})"))
    for kind in ("notes", "markers"):
        items = sorted((n.t_ns, n.text, r.number) for r in runs for n in getattr(r, kind))
        if items:
            nwb.add_acquisition(AnnotationSeries(
                name=kind, data=[f"run {n}: {text}" for _, text, n in items],
                timestamps=_seconds([t for t, _, _ in items], t0),
                description=f"the operator's {kind}, on the coordinator clock"))
    labels = [(lab, r.number) for r in runs for lab in r.labels]
    if labels:
        table = TimeIntervals(name="labels", description="labelled intervals and instants (handle label, handle annotate)")
        for col, desc in (("label", "label"), ("run", "run number"), ("by", "the annotator"), ("note", "note")):
            table.add_column(name=col, description=desc)
        for lab, number in sorted(labels, key=lambda x: x[0].start_ns):
            table.add_interval(start_time=(lab.start_ns - t0) / 1e9, stop_time=(lab.end_ns - t0) / 1e9,
                               label=lab.label, run=number, by=lab.by, note=lab.note)
        nwb.add_time_intervals(table)
    with NWBHDF5IO(out, "w") as io:
        io.write(nwb)
    return out


SPECIES = "Homo sapiens"
UNKNOWN_SEX = "U"  # NWB's value for an unknown sex
UNKNOWN_AGE = "P0D/"  # an open ISO 8601 duration range: an age of at least nothing, i.e. not known


def _subject(subject_class, participants: list[str], session_dir: str, sex: str | None, age: str | None):
    """The NWB subject: the one participant, or ``unknown`` / ``multiple``; unknown fields with a warning."""
    if len(participants) == 1:
        sid, desc = participants[0], "pseudonymous participant id"
    elif participants:
        sid, desc = "multiple", f"pseudonymous participant ids: {', '.join(participants)}"
        _warn(f"{session_dir}: the runs have {len(participants)} participants ({', '.join(participants)}); the NWB "
              "subject is 'multiple' (export one participant's runs per file to keep each)")
    else:
        sid, desc = "unknown", "no participant in the experiment metadata"
        _warn(f"{session_dir}: no run names a participant; the NWB subject is 'unknown'")
    missing = [what for what, value in (("sex", sex), ("age", age)) if not value]
    if missing:
        _warn(f"{session_dir}: the subject's {' and '.join(missing)} not given (--subject-sex, --subject-age); "
              f"written as unknown ({'sex ' + UNKNOWN_SEX if not sex else ''}"
              f"{', ' if len(missing) == 2 else ''}{'age ' + UNKNOWN_AGE if not age else ''})")
    return subject_class(subject_id=sid, species=SPECIES, description=desc, sex=sex or UNKNOWN_SEX,
                         age=age or UNKNOWN_AGE)


def _warn(text: str) -> None:
    print(f"warning: {text}", file=sys.stderr)


def _first_sample(run) -> int | None:
    firsts = [int(s.t_ns[0]) for rec in run.clients.values() for s in rec.streams.values() if len(s)]
    return min(firsts) if firsts else None


def _last_sample(run) -> int | None:
    lasts = [int(s.t_ns[-1]) for rec in run.clients.values() for s in rec.streams.values() if len(s)]
    return max(lasts) if lasts else None


def _verdict_text(verdict) -> str:
    if verdict is None:
        return ""
    if isinstance(verdict, dict):
        return str(verdict.get("verdict") or verdict.get("state") or verdict)
    return str(verdict)
