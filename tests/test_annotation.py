"""Annotation: label dictionaries, annotators' labels (stored as ``handle label`` stores them, never touching a
recording), their text / XML / NWB / BIDS exports, and the annotators' agreement table."""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import xml.etree.ElementTree as ET

import pytest

from acq_common.errors import LabelError
from formats.regions import PRIMITIVE_NAMES, PRIMITIVES
from importers import load_session
from importers.agreement import cohen_kappa, session_agreement
from importers.annotate_cli import DEFAULT_ACTION, DefaultActionParsers
from importers.label_dictionary import load_dictionary
from importers.labels import add_label, read_labels
from tests.test_experiment import T0, _digests, session_dir  # noqa: F401  (the hand-made session fixture)

REPO = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
RUN3 = T0 + 3 * 10**10  # run 3's scheduled start in the fixture


def _handle(*args: str) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "acq_console.main", *args], capture_output=True, text=True,
                          env={**os.environ, "PYTHONPATH": REPO}, timeout=120)


# -- dictionaries ---------------------------------------------------------------------------------
def test_the_default_dictionary_holds_the_grasp_models_primitives_and_the_in_hand_categories():
    d = load_dictionary()
    prims = [e for e in d.entries if e.group == "grasp primitive"]
    assert tuple(e.name for e in prims) == PRIMITIVES
    assert [e.description for e in prims] == [PRIMITIVE_NAMES[p] for p in PRIMITIVES]
    assert len({e.key for e in d.entries}) == len(d.entries)
    in_hand = {e.name for e in d.entries if e.group == "in-hand manipulation"}
    assert {"InHand_shift", "InHand_simple_rotation", "InHand_complex_rotation"} <= in_hand
    assert d.by_key("3").name == "Primitive_3" and d.get("slip").kind == "instant"


GOOD_TOML = '[[label]]\nname = "P1"\nkey = "a"\n\n[[label]]\nname = "slip"\nkey = "s"\nkind = "instant"\n'


@pytest.mark.parametrize("text, suffix, words", [
    ('[[label]]\nname = "a"\nkey = "x"\n\n[[label]]\nname = "b"\nkey = "x"\n', "toml",
     "line 5: the key 'x' is already used by the label on line 1"),
    ('[[label]]\nname = "a"\nkey = "x"\n[[label]]\nname = "a"\nkey = "y"\n', "toml",
     "line 4: the name 'a' is already used by the label on line 1"),
    ('[[label]]\nname = "a"\nkey = "xy"\n', "toml", "line 1: the key of 'a' must be one printable character"),
    ('[[label]]\nname = "a"\nkey = "x"\nkind = "span"\n', "toml", "must be one of interval, instant"),
    ('[[label]]\nname = "a b"\nkey = "x"\n', "toml", "line 1: "),
    ('[[label]]\nname = "a"\nkey = "x"\ncolour = 1\n', "toml", "unknown field(s) colour"),
    ('[[label]]\nname = "a"\n', "toml", "needs a key"),
    ('[[label]\n', "toml", "not valid TOML"),
    ('[label]\nname = "a"\n', "toml", "list of [[label]] tables"),
    ('{"labels": [\n {"name": "a", "key": "x"},\n {"name": "b", "key": "x"}\n]}\n', "json",
     "line 3: the key 'x' is already used by the label on line 2"),
    ('{"labels": [\n {"name": "a", "key": "x"},\n', "json", "not valid JSON"),
    ('{"labels": []}', "json", "has no labels"),
])
def test_bad_dictionaries_are_refused_with_the_file_and_the_line(tmp_path, text, suffix, words):
    path = tmp_path / f"labels.{suffix}"
    path.write_text(text)
    with pytest.raises(LabelError) as err:
        load_dictionary(path)
    assert str(path) in str(err.value) and words in str(err.value), str(err.value)


def test_a_lab_dictionary_in_toml_or_json_is_read(tmp_path):
    (tmp_path / "lab.toml").write_text(GOOD_TOML)
    (tmp_path / "lab.json").write_text(json.dumps({"labels": [{"name": "P1", "key": "a"},
                                                             {"name": "slip", "key": "s", "kind": "instant"}]}))
    for name in ("lab.toml", "lab.json"):
        d = load_dictionary(tmp_path / name)
        assert d.names() == ("P1", "slip") and d.by_key("s").kind == "instant"


# -- labels by annotators -------------------------------------------------------------------------
def test_annotators_label_from_the_cli_and_load_session_reads_each_annotator_back(session_dir, tmp_path):
    before = _digests(session_dir)
    out = _handle("annotate", "add", session_dir, "--run", "3", "--annotator", "alice", "--key", "3",
                  "--from", "1", "--to", "2.5", "--note", "firm")
    assert out.returncode == 0 and "'Primitive_3' 1..2.5 s by alice" in out.stdout, out.stderr
    out = _handle("annotate", "add", session_dir, "--run", "3", "--annotator", "bob", "--label", "Primitive_3",
                  "--from", "1.5", "--to", "2.5")
    assert out.returncode == 0, out.stderr
    out = _handle("annotate", "add", session_dir, "--run", "3", "--annotator", "bob", "--key", "s", "--at", "2")
    assert out.returncode == 0 and "'slip' at 2 s by bob" in out.stdout, out.stderr
    refused = [
        (("--key", "z", "--at", "1"), "no label has the key 'z'"),
        (("--label", "P9", "--at", "1"), "'P9' is not in the dictionary"),
        (("--key", "s", "--from", "1", "--to", "2"), "slip is an instant label: give --at"),
        (("--key", "1", "--at", "1", "--from", "1"), "either --at"),
        (("--key", "1", "--from", "2", "--to", "1"), "end must come after its start"),
    ]
    for extra, words in refused:
        out = _handle("annotate", "add", session_dir, "--run", "3", "--annotator", "carol", *extra)
        assert out.returncode == 1 and words in out.stderr, (extra, out.stderr)
    labels = load_session(session_dir).runs[3].labels
    assert [(x.by, x.label, x.start_ns - RUN3, x.end_ns - RUN3, x.tool) for x in labels] == [
        ("alice", "Primitive_3", 10**9, 25 * 10**8, "handle annotate"),
        ("bob", "Primitive_3", 15 * 10**8, 25 * 10**8, "handle annotate"),
        ("bob", "slip", 2 * 10**9, 2 * 10**9, "handle annotate")]
    assert labels[2].instant and not labels[0].instant and labels[0].note == "firm"
    assert _digests(session_dir) == before  # no recording byte changed


def test_labels_export_as_text_and_xml(session_dir, tmp_path):
    add_label(session_dir, 3, "Primitive_3", RUN3 + 10**9, RUN3 + 25 * 10**8, by="alice", note="a\tb")
    add_label(session_dir, 3, "slip", RUN3 + 2 * 10**9, RUN3 + 2 * 10**9, by="bob")
    add_label(session_dir, 2, "Primitive_1", T0 + 2 * 10**10, T0 + 2 * 10**10 + 10**9, by="bob")
    out = _handle("annotate", "export", session_dir, "--run", "3")
    assert out.returncode == 0, out.stderr
    rows = [ln.split("\t") for ln in out.stdout.splitlines() if not ln.startswith("#")]
    assert rows[0] == ["run", "annotator", "label", "kind", "start_s", "end_s", "start_ns", "end_ns", "note"]
    assert rows[1] == ["3", "alice", "Primitive_3", "interval", "1.000000", "2.500000", str(RUN3 + 10**9),
                       str(RUN3 + 25 * 10**8), "a b"]
    assert rows[2][:6] == ["3", "bob", "slip", "instant", "2.000000", "2.000000"] and len(rows) == 3
    target = tmp_path / "labels.xml"
    out = _handle("annotate", "export", session_dir, "--format", "xml", "--annotator", "bob", "--out", str(target))
    assert out.returncode == 0, out.stderr
    root = ET.parse(target).getroot()
    assert root.tag == "annotations" and root.get("session") == "s1" and root.get("timebase") == "coordinator"
    got = [(r.get("number"), lab.get("annotator"), lab.get("name"), lab.get("kind"), lab.get("start_s"))
           for r in root.iter("run") for lab in r.iter("label")]
    assert got == [("2", "bob", "Primitive_1", "interval", "0.000000"), ("3", "bob", "slip", "instant", "2.000000")]
    again = _handle("annotate", "export", session_dir, "--format", "xml", "--out", str(target))
    assert again.returncode == 1 and "already exists" in again.stderr


def test_annotators_labels_go_into_the_nwb_intervals_and_the_bids_events(session_dir, tmp_path):
    from pynwb import NWBHDF5IO

    add_label(session_dir, 3, "Primitive_3", RUN3 + 10**9, RUN3 + 25 * 10**8, by="alice")
    add_label(session_dir, 3, "slip", RUN3 + 2 * 10**9, RUN3 + 2 * 10**9, by="bob")
    out = _handle("session", "export", session_dir, "--nwb", str(tmp_path / "s.nwb"), "--bids", str(tmp_path / "b"))
    assert out.returncode == 0, out.stderr
    with NWBHDF5IO(str(tmp_path / "s.nwb"), "r") as io:
        labels = io.read().intervals["labels"].to_dataframe()
        assert list(labels["by"]) == ["alice", "bob"] and list(labels["label"]) == ["Primitive_3", "slip"]
        assert list(labels["start_time"]) == [21.0, 22.0] and list(labels["stop_time"]) == [22.5, 22.0]
    events = tmp_path / "b/sub-p01/ses-s1/motion/sub-p01_ses-s1_task-press_acq-soft_run-3_events.tsv"
    rows = [ln.split("\t") for ln in events.read_text().splitlines()]
    assert rows[0] == ["onset", "duration", "trial_type", "value", "annotator"]
    assert ["1.000000", "1.500000", "label", "Primitive_3", "alice"] in rows
    assert ["2.000000", "0.000000", "label", "slip", "bob"] in rows
    assert "annotator" in json.loads(events.with_suffix(".json").read_text())


# -- agreement ------------------------------------------------------------------------------------
def test_cohens_kappa_matches_the_textbook_formula():
    observed, kappa = cohen_kappa(list("aabbab"), list("ababab"))
    # p_o = 4/6; p_e = (3/6 * 3/6) * 2 = 1/2
    assert observed == pytest.approx(4 / 6) and kappa == pytest.approx((4 / 6 - 0.5) / 0.5)
    assert cohen_kappa(["x"] * 3, ["x"] * 3) == (1.0, None)  # undefined: one category everywhere


def test_the_agreement_table_compares_annotators_per_run_on_a_frame_grid(session_dir):
    # run 3 lasts 5 s: alice P3 over [1, 3) s, bob P3 over [2, 3) s and P1 over [3, 4) s
    add_label(session_dir, 3, "Primitive_3", RUN3 + 10**9, RUN3 + 3 * 10**9, by="alice")
    add_label(session_dir, 3, "Primitive_3", RUN3 + 2 * 10**9, RUN3 + 3 * 10**9, by="bob")
    add_label(session_dir, 3, "Primitive_1", RUN3 + 3 * 10**9, RUN3 + 4 * 10**9, by="bob")
    add_label(session_dir, 3, "slip", RUN3 + 4 * 10**9, RUN3 + 4 * 10**9, by="alice")
    add_label(session_dir, 3, "slip", RUN3 + 4 * 10**9 + 10**7, RUN3 + 4 * 10**9 + 10**7, by="bob")
    add_label(session_dir, 2, "Primitive_1", T0 + 2 * 10**10, T0 + 2 * 10**10 + 10**9, by="alice")
    [row] = session_agreement(session_dir, grid_s=0.1)
    # 50 cells: both none 20 (0-1 s, 4-5 s), alice P3 / bob none 10, both P3 10, none / P1 10
    assert (row.run, row.a, row.b, row.cells) == (3, "alice", "bob", 50)
    p_o, p_e = 30 / 50, (30 / 50) * (30 / 50) + (20 / 50) * (10 / 50)
    assert row.observed == pytest.approx(p_o) and row.kappa == pytest.approx((p_o - p_e) / (1 - p_e))
    assert row.overlap == {"Primitive_1": 0.0, "Primitive_3": pytest.approx(0.5)}
    assert (row.instants_matched, row.instants) == (2, 2)  # 10 ms apart, within one 100 ms cell
    out = _handle("annotate", "agreement", session_dir, "--grid", "0.1", "--json")
    assert out.returncode == 0, out.stderr
    doc = json.loads(out.stdout)
    assert doc["pairs"][0]["grid_s"] == 0.1 and doc["pairs"][0]["kappa"] == pytest.approx(row.kappa)
    out = _handle("annotate", "agreement", session_dir, "--grid", "0.1")
    assert "alice / bob" in out.stdout and f"{row.kappa:.3f}" in out.stdout and "Primitive_3 0.50" in out.stdout
    # the grid of the glove's samples (100 Hz): 500 cells over the 5 s run, the same proportions
    [framed] = session_agreement(session_dir, frames_of="glove")
    assert framed.grid_s == pytest.approx(0.01, rel=1e-3) and framed.cells == 500
    assert framed.kappa == pytest.approx(row.kappa, abs=0.01)
    out = _handle("annotate", "agreement", session_dir, "--frames-of", "camera")
    assert out.returncode == 1 and "no recording of client 'camera'" in out.stderr and "clients: glove" in out.stderr
    out = _handle("annotate", "agreement", session_dir, "--grid", "0")
    assert out.returncode == 1 and "grid step must be positive" in out.stderr


def test_a_word_that_is_no_action_goes_to_the_groups_default_action():
    def group(with_default: bool) -> argparse.ArgumentParser:
        top = argparse.ArgumentParser(prog="annotate")
        sub = top.add_subparsers(dest="action", required=True, action=DefaultActionParsers)
        sub.add_parser("agreement").add_argument("session")
        if with_default:
            sub.add_parser(DEFAULT_ACTION).add_argument("session")
        return top

    args = group(True).parse_args(["pilot-01"])
    assert (args.action, args.session) == (DEFAULT_ACTION, "pilot-01")
    assert group(True).parse_args(["agreement", "pilot-01"]).action == "agreement"
    with pytest.raises(SystemExit):  # no default action registered: argparse's own "invalid choice"
        group(False).parse_args(["pilot-01"])


def test_a_session_without_labels_has_no_agreement_rows(session_dir):
    assert read_labels(session_dir, 1) == [] and session_agreement(session_dir) == []
