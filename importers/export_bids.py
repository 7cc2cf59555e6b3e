"""Export a collected session's motion data to BIDS (the Motion datatype, BIDS 1.9), with its experiment.

BIDS motion covers the tracker (``polhemus/pose``: ``POS`` x y z in cm and
``ORNT`` quaternion per active station) and the glove (``cyberglove/joints``:
``JNTANG``, the raw bend-sensor bytes). Tactile pressure has no BIDS datatype
and is left out (the NWB export carries it). Layout::

    dataset_description.json  participants.tsv  participants.json  README
    sub-<participant>/ses-<session>/motion/
        sub-P_ses-S_task-T_tracksys-<polhemus|cyberglove>_acq-<condition>_run-<N>_motion.tsv   (no header)
        ..._motion.json      TaskName, TaskDescription (the instructions), SamplingFrequency, ...
        ..._channels.tsv     name, component, type, tracked_point, units
        sub-P_ses-S_task-T_acq-<condition>_run-<N>_events.tsv   onset, duration, trial_type, value, annotator
        ..._events.json      the columns' descriptions
    handle-acq.json          per motion file: session, run, client, stream, condition, protocol, timebase
                             (listed in .bidsignore: BIDS sidecars take no keys of their own)

``run-<N>`` is the run number of the session; labels are the run's metadata
with everything but letters and digits removed (BIDS labels are alphanumeric).
The first column of every ``_motion.tsv`` is a ``LATENCY`` channel: seconds
from the run's scheduled start on the coordinator timebase. ``events.tsv``
holds the run itself (``trial_type`` = its condition), its notes and markers
(``note`` / ``marker``, ``value`` = the text) and its labels (``label``, with
``annotator``).
Only runs the operator kept are exported.
"""

from __future__ import annotations

import json
import os
import re
import sys

import numpy as np

from acq_common.errors import FormatError

from .align import align_recording
from .experiment import read_manifest
from .session import Run, load_session

BIDS_VERSION = "1.9.0"
TRACKSYS = {"polhemus/pose": "polhemus", "cyberglove/joints": "cyberglove"}
MANUFACTURER = {"polhemus": "Polhemus (Liberty)", "cyberglove": "CyberGlove Systems (CyberGlove II)"}


def label(text: str | None, default: str) -> str:
    """A BIDS label: letters and digits only."""
    out = re.sub(r"[^A-Za-z0-9]", "", str(text or ""))
    return out or default


def export_bids(session_dir: str | os.PathLike, root: str | os.PathLike, *, strict: bool = True) -> list[str]:
    """Write the session's motion data under ``root`` (a BIDS dataset); returns the files written."""
    session_dir, root = os.fspath(session_dir), os.fspath(root)
    if os.path.exists(root) and os.listdir(root):
        raise FormatError(f"{root}: exists and is not empty; an export never overwrites files")
    session = load_session(session_dir, strict=strict)
    if session.cameras_left_out("BIDS motion"):
        print(f"warning: {session.cameras_left_out('BIDS motion')}", file=sys.stderr)
    doc = read_manifest(session_dir) or {}
    protocol = doc.get("protocol") or {}
    written: list[str] = []
    participants: set[str] = set()
    sources: dict[str, dict] = {}
    ses = label(session.name, "1")
    for run in session.select(kept_only=True):
        sub = label(run.participant, "unknown")
        streams = [(cid, rec, name) for cid, rec in sorted(run.clients.items()) for name in rec.streams
                   if name in TRACKSYS and len(rec.streams[name])]
        if not streams:
            continue
        participants.add(sub)
        folder = os.path.join(root, f"sub-{sub}", f"ses-{ses}", "motion")
        os.makedirs(folder, exist_ok=True)
        base = f"sub-{sub}_ses-{ses}_task-{label(run.task, 'run')}"
        tail = f"_acq-{label(run.condition, 'none')}_run-{run.number}"
        t0 = run.info.start_ns or min(int(rec.streams[n].t_ns[0]) for _, rec, n in streams)
        for cid, rec, name in streams:
            aligned = align_recording(rec, missing="keep")
            stem = os.path.join(folder, f"{base}_tracksys-{TRACKSYS[name]}{tail}")
            written += _motion_files(stem, aligned.streams[name], t0, run, TRACKSYS[name])
            sources[os.path.relpath(stem + "_motion.tsv", root)] = provenance(run, cid, name, protocol)
        written += _events(os.path.join(folder, f"{base}{tail}_events.tsv"), run, t0)
    if not written:
        raise FormatError(f"{session_dir}: no kept run has tracker or glove data; BIDS motion has nothing to hold")
    written += _dataset_files(root, session.name, protocol, participants, sources)
    return written


def provenance(run: Run, cid: str, stream: str, protocol: dict) -> dict:
    """Where a motion file comes from (kept in ``handle-acq.json``: BIDS sidecars take no extra keys)."""
    return {"session": os.path.basename(os.path.dirname(run.path)), "run": run.number, "run_name": run.name,
            "client": cid, "stream": stream, "condition": run.condition, "repetition": run.repetition,
            "protocol": protocol.get("name"), "timebase": "coordinator clock, seconds from the run's start"}


def _motion_files(stem: str, s, t0: int, run: Run, tracksys: str) -> list[str]:
    columns, channels = COLUMNS[s.spec.name](s)
    t = (s.t_ns.astype(np.int64) - t0) / 1e9
    data = np.column_stack([t] + columns)
    with open(stem + "_motion.tsv", "w", encoding="utf-8") as f:
        for row in data:  # latency to the microsecond, then the values
            f.write(f"{row[0]:.6f}\t" + "\t".join("n/a" if not np.isfinite(v) else f"{v:.9g}" for v in row[1:]) + "\n")
    span = float(t[-1] - t[0]) if len(t) > 1 else 0.0
    counts = {k: sum(1 for c in channels if c[2] == k) for k in ("POS", "ORNT", "JNTANG")}
    meta = {
        "TaskName": label(run.task, "run"), "TaskDescription": run.meta.get("instructions", ""),
        "SamplingFrequency": float(s.spec.rate_hz),
        "SamplingFrequencyEffective": (len(t) - 1) / span if span > 0 else float(s.spec.rate_hz),
        "TrackingSystemName": tracksys, "Manufacturer": MANUFACTURER[tracksys],
        "RecordingDuration": span, "RecordingType": "continuous", "MotionChannelCount": len(channels) + 1,
        "LATENCYChannelCount": 1, **{f"{k}ChannelCount": v for k, v in counts.items() if v},
        "SubjectArtefactDescription": "n/a",
    }
    with open(stem + "_motion.json", "w", encoding="utf-8") as f:
        json.dump(meta, f, indent=1)
    with open(stem + "_channels.tsv", "w", encoding="utf-8") as f:
        f.write("name\tcomponent\ttype\ttracked_point\tunits\n")
        f.write("latency\tn/a\tLATENCY\tn/a\ts\n")
        for name, comp, kind, point, units in channels:
            f.write(f"{name}\t{comp}\t{kind}\t{point}\t{units}\n")
    return [stem + "_motion.tsv", stem + "_motion.json", stem + "_channels.tsv"]


def _joint_columns(s):
    """A column per joint sensor, with its channel rows (name, component, type, tracked point, units)."""
    names = s.spec.channels
    return [s.values[:, i].astype(np.float64) for i in range(len(names))], \
        [(n, "n/a", "JNTANG", n, "raw") for n in names]


def _station_columns(s):
    """Position and orientation columns of each active station, with their channel rows (as above)."""
    cols, chans = [], []
    for st in range(s.values.shape[1]):
        if not np.isfinite(s.values[:, st, :]).any():
            continue  # an inactive station
        for j, (comp, kind, units) in enumerate((("x", "POS", "cm"), ("y", "POS", "cm"), ("z", "POS", "cm"),
                                                  ("quat_w", "ORNT", "n/a"), ("quat_x", "ORNT", "n/a"),
                                                  ("quat_y", "ORNT", "n/a"), ("quat_z", "ORNT", "n/a"))):
            cols.append(s.values[:, st, j].astype(np.float64))
            chans.append((f"station{st + 1}_{comp}", comp, kind, f"station{st + 1}", units))
    return cols, chans


# stream -> its data columns and channel rows; the streams of TRACKSYS
COLUMNS = {"cyberglove/joints": _joint_columns, "polhemus/pose": _station_columns}


EVENT_COLUMNS = {
    "trial_type": {"Description": "what the row is",
                   "Levels": {"run": "the run (value: its condition)", "note": "an operator's note (value: its text)",
                              "marker": "an operator's marker (value: its text)",
                              "label": "a labelled interval or instant (value: the label)"}},
    "value": {"Description": "the condition, the note or marker text, or the label"},
    "annotator": {"Description": "who made the label (n/a for rows that are not labels)"},
}


def _events(path: str, run: Run, t0: int) -> list[str]:
    rows = []
    if run.info.start_ns and run.info.stop_ns:
        rows.append((0.0, (run.info.stop_ns - run.info.start_ns) / 1e9, "run", run.condition or "n/a", "n/a"))
    rows += [((n.t_ns - t0) / 1e9, 0.0, n.kind, n.text, "n/a") for n in run.notes + run.markers]
    rows += [((lab.start_ns - t0) / 1e9, lab.duration_s, "label", lab.label, lab.by or "n/a") for lab in run.labels]
    with open(path, "w", encoding="utf-8") as f:
        f.write("onset\tduration\ttrial_type\tvalue\tannotator\n")
        for onset, dur, kind, value, who in sorted(rows, key=lambda r: r[0]):
            clean = [str(v).replace("\t", " ").replace("\n", " ") for v in (value, who)]
            f.write(f"{onset:.6f}\t{dur:.6f}\t{kind}\t{clean[0]}\t{clean[1]}\n")
    sidecar = path[: -len(".tsv")] + ".json"
    with open(sidecar, "w", encoding="utf-8") as f:
        json.dump(EVENT_COLUMNS, f, indent=1)
    return [path, sidecar]


def _readme(session: str, protocol: dict) -> str:
    return (f"Motion data of the handle-acq session {session}"
            + (f", protocol {protocol['name']}" if protocol.get("name") else "") + ".\n\n"
            "Tracker poses (tracksys-polhemus: POS in cm, ORNT as quaternions per station) and glove joints "
            "(tracksys-cyberglove: JNTANG, the raw bend-sensor values) per run; each motion.tsv starts with a "
            "LATENCY channel, seconds from the run's scheduled start on the coordinator clock, and its "
            "channels.tsv names every column. events.tsv holds the run, the operator's notes and markers, and "
            "the annotators' labels. handle-acq.json says which recording, client and stream each motion file "
            "comes from. Tactile pressure has no BIDS datatype and is in the session's NWB export.\n")


def _dataset_files(root: str, session: str, protocol: dict, participants: set[str],
                   sources: dict[str, dict]) -> list[str]:
    desc = {"Name": protocol.get("title") or f"handle-acq session {session}", "BIDSVersion": BIDS_VERSION,
            "DatasetType": "raw", "GeneratedBy": [{"Name": "handle-acq", "Description": "handle session export --bids"}]}
    files = {
        "dataset_description.json": json.dumps(desc, indent=1),
        "participants.tsv": "participant_id\n" + "".join(f"sub-{p}\n" for p in sorted(participants)),
        "participants.json": json.dumps({"participant_id": {"Description": "pseudonymous participant id"}}, indent=1),
        "handle-acq.json": json.dumps({"format": "handle-acq-bids-provenance", "files": sources}, indent=1),
        ".bidsignore": "handle-acq.json\n",
        "README": _readme(session, protocol),
    }
    out = []
    for name, text in files.items():
        path = os.path.join(root, name)
        with open(path, "w", encoding="utf-8") as f:
            f.write(text)
        out.append(path)
    return out
