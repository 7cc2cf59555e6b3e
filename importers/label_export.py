"""A session's labels as plain text or XML, one file for the whole session (``handle annotate export``).

Both formats carry, per label: the run, the annotator (``by``), the label, its
start and end in seconds from the run's scheduled start and in Unix ns of the
coordinator clock, its kind (``interval`` or ``instant``) and its note.

Text (tab-separated, UTF-8, ``#`` lines are comments; tabs and newlines in a
note become spaces)::

    # handle-acq labels; session pilot-01; timebase coordinator
    run	annotator	label	kind	start_s	end_s	start_ns	end_ns	note
    3	alice	Primitive_3	interval	1.250000	2.500000	1700000001250000000	1700000002500000000

XML::

    <annotations format="handle-annotations" version="1" session="pilot-01" timebase="coordinator">
      <run number="3" name="p01-press-soft-3" start_ns="1700000000000000000">
        <label id="1" annotator="alice" name="Primitive_3" kind="interval" start_s="1.250000"
               end_s="2.500000" start_ns="..." end_ns="...">note text</label>
      </run>
    </annotations>

Runs without a scheduled start count seconds from their first label.
"""

from __future__ import annotations

import os
import xml.etree.ElementTree as ET
from collections.abc import Sequence

from acq_common.errors import LabelError

from .experiment import RunInfo, run_infos
from .labels import Label

FORMATS = ("text", "xml")
COLUMNS = ("run", "annotator", "label", "kind", "start_s", "end_s", "start_ns", "end_ns", "note")


def _selected(session_dir: str, annotators: Sequence[str] | None, run: int | None) -> list[tuple[RunInfo, list[Label]]]:
    infos = run_infos(session_dir)
    if run is not None and run not in infos:
        raise LabelError(f"{session_dir}: no run {run} (runs: {', '.join(map(str, infos)) or 'none'})")
    out = []
    for number, info in infos.items():
        if run is None or number == run:
            labs = [x for x in info.labels if not annotators or x.by in annotators]
            out.append((info, sorted(labs, key=lambda x: (x.start_ns, x.by, x.id))))
    return out


def _t0(info: RunInfo, labels: Sequence[Label]) -> int:
    if info.start_ns is not None:
        return info.start_ns
    return min((x.start_ns for x in labels), default=0)


def _clean(text: str) -> str:
    return text.replace("\t", " ").replace("\r", " ").replace("\n", " ")


def labels_text(session_dir: str, *, annotators: Sequence[str] | None = None, run: int | None = None) -> str:
    """The session's labels in the text format."""
    name = os.path.basename(os.path.normpath(session_dir))
    lines = [f"# handle-acq labels; session {name}; timebase coordinator", "\t".join(COLUMNS)]
    for info, labs in _selected(session_dir, annotators, run):
        t0 = _t0(info, labs)
        for x in labs:
            lines.append("\t".join([str(info.number), _clean(x.by), x.label, "instant" if x.instant else "interval",
                                    f"{(x.start_ns - t0) / 1e9:.6f}", f"{(x.end_ns - t0) / 1e9:.6f}",
                                    str(x.start_ns), str(x.end_ns), _clean(x.note)]))
    return "\n".join(lines) + "\n"


def labels_xml(session_dir: str, *, annotators: Sequence[str] | None = None, run: int | None = None) -> str:
    """The session's labels in the XML format."""
    root = ET.Element("annotations", {"format": "handle-annotations", "version": "1",
                                      "session": os.path.basename(os.path.normpath(session_dir)),
                                      "timebase": "coordinator"})
    for info, labs in _selected(session_dir, annotators, run):
        t0 = _t0(info, labs)
        el = ET.SubElement(root, "run", {"number": str(info.number), "name": info.name, "start_ns": str(t0)})
        for x in labs:
            lab = ET.SubElement(el, "label", {
                "id": str(x.id), "annotator": x.by, "name": x.label, "kind": "instant" if x.instant else "interval",
                "start_s": f"{(x.start_ns - t0) / 1e9:.6f}", "end_s": f"{(x.end_ns - t0) / 1e9:.6f}",
                "start_ns": str(x.start_ns), "end_ns": str(x.end_ns)})
            lab.text = x.note
    ET.indent(root)
    return '<?xml version="1.0" encoding="UTF-8"?>\n' + ET.tostring(root, encoding="unicode") + "\n"


def export_labels(session_dir: str, fmt: str, **options) -> str:
    """The labels in ``fmt`` (``text`` or ``xml``)."""
    if fmt not in FORMATS:
        raise LabelError(f"unknown label export format {fmt!r} (formats: {', '.join(FORMATS)})")
    return labels_text(session_dir, **options) if fmt == "text" else labels_xml(session_dir, **options)
