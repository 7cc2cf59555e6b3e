"""Experiment protocols (parsing, plans, refusals), run metadata checks, post-hoc labels that never
touch a recording, and the importers' view of a session's experiment (names, conditions, notes,
markers, labels, verdicts, the session table, selection by condition)."""

from __future__ import annotations

import hashlib
import json
import os
import subprocess
import sys

import numpy as np
import pytest

from acq_common.errors import ExperimentError, HandleError, LabelError, ProtocolError
from acq_common.experiment import check_note_kind, check_run_meta
from acq_server.experiment import format_plan, load_protocol, shipped, with_duration
from acq_synthetic.recordings import synthesize
from importers import load_session
from importers.experiment import session_table
from importers.labels import add_label, edit_label, read_labels, remove_label

REPO = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))

BASE = """
[protocol]
name = "t1"
participants = ["p01", "p02"]
duration_s = 2
[[task]]
name = "a"
conditions = ["x", "y"]
repetitions = 2
order = "{order}"
instructions = "do {{condition}} ({{repetition}})"
"""


def _write(tmp_path, text: str, name: str = "p.toml") -> str:
    path = tmp_path / name
    path.write_text(text)
    return str(path)


@pytest.mark.parametrize("order, expect", [
    ("blocked", ["x-1", "x-2", "y-1", "y-2"]), ("interleaved", ["x-1", "y-1", "x-2", "y-2"])])
def test_plan_orders_conditions_and_repetitions(tmp_path, order, expect):
    p = load_protocol(_write(tmp_path, BASE.format(order=order)))
    plan = p.plan()
    assert [f"{i.condition}-{i.repetition}" for i in plan] == expect * 2
    assert [i.participant for i in plan] == ["p01"] * 4 + ["p02"] * 4
    assert [i.item for i in plan] == list(range(1, 9))
    assert plan[1].instructions == f"do {expect[1][0]} ({expect[1][2]})" and plan[0].duration_s == 2.0
    assert plan[0].name == "p01-a-x-1"
    meta = plan[5].meta("t1", attempt=2)
    assert meta["participant"] == "p02" and meta["attempt"] == 2 and meta["protocol"] == "t1"
    assert "8 runs, 16 s of recording" in format_plan(p)
    assert {i.duration_s for i in with_duration(p, 0.5).plan()} == {0.5}


@pytest.mark.parametrize("text, words", [
    ("[protocol]\nname='t'\n", "no [[task]]"),
    ("[[task]]\nname='a'\nconditions=['x']\n", "no [protocol]"),
    ("[protocol]\nname='t'\ncolour=1\n[[task]]\nname='a'\nconditions=['x']\n", "unknown key(s) colour"),
    ("[protocol]\nname='t'\n[[task]]\nname='a'\nconditions=['x', 'x']\n", "distinct"),
    ("[protocol]\nname='t'\n[[task]]\nname='a'\nconditions=['../x']\n", "condition"),
    ("[protocol]\nname='t'\n[[task]]\nname='a'\nconditions=['x']\nrepetitions=0\n", "repetitions"),
    ("[protocol]\nname='t'\n[[task]]\nname='a'\nconditions=['x']\norder='random'\n", "order"),
    ("[protocol]\nname='t'\n[[task]]\nname='a'\nconditions=['x']\ninstructions='{colour}'\n", "instructions"),
    ("[protocol]\nname='t'\nduration_s=-1\n[[task]]\nname='a'\nconditions=['x']\n", "duration_s"),
    ("[protocol]\nname='t'\nparticipants=['a b']\n[[task]]\nname='a'\nconditions=['x']\n", "participant"),
    ("[protocol\n", "not valid TOML"),
])
def test_bad_protocols_are_refused_with_the_file_and_the_reason(tmp_path, text, words):
    path = _write(tmp_path, text)
    with pytest.raises(ExperimentError) as err:
        load_protocol(path)
    assert path in str(err.value) and words in str(err.value)


def test_the_shipped_protocols_load_and_plan_the_thesis_experiments():
    assert set(shipped()) >= {"grasp-primitives", "softness-reference", "softness-object"}
    grasp = load_protocol("grasp-primitives")
    train = [i for i in grasp.plan() if i.task == "train"]
    assert len(train) == 35 and {i.condition for i in train} == {f"P{k}" for k in range(1, 8)}
    assert all(sum(i.condition == f"P{k}" for i in train) == 5 for k in range(1, 8))
    ref = load_protocol("softness-reference")
    assert [i.condition for i in ref.plan()] == ["soft", "medium", "hard"] and "ten" in ref.plan()[0].instructions
    assert ref.devices == ("tekscan", "polhemus")
    obj = load_protocol("softness-object")
    assert obj.task("explore").simulation["materials"]["soft-hard"] == ["soft", "hard"]
    with pytest.raises(ExperimentError, match="no such protocol"):
        load_protocol("no-such-protocol")


def test_run_metadata_and_note_kinds_are_checked():
    assert check_run_meta({"task": "a", "repetition": 3}) == {"task": "a", "repetition": 3}
    assert check_run_meta(None) == {}
    for bad in ({"colour": "x"}, {"task": "../etc"}, {"repetition": "3"}, {"repetition": -1}, ["task"],
                {"instructions": "a\x00b"}):
        with pytest.raises(ProtocolError):
            check_run_meta(bad)
    assert check_note_kind(None) == "note" and check_note_kind("marker") == "marker"
    with pytest.raises(ProtocolError):
        check_note_kind("shout")


# -- a collected session made by hand ---------------------------------------------------------
T0 = 1_700_000_000_000_000_000


@pytest.fixture()
def session_dir(tmp_path):
    folder = tmp_path / "s1"
    runs = []
    for n, cond in ((1, "soft"), (2, "hard"), (3, "soft")):
        os.makedirs(folder / f"run-{n:03d}")
        for sfx in ("xml", "mcap"):
            synthesize("cyberglove", str(folder / f"run-{n:03d}" / f"glove.{sfx}"), seconds=0.2, seed=n)
        runs.append({"number": n, "dir": f"run-{n:03d}", "name": f"p01-press-{cond}-{n}", "state": "stopped",
                     "scheduled_start_ns": T0 + n * 10**10, "scheduled_stop_ns": T0 + n * 10**10 + 5 * 10**9,
                     "clients": {"glove": {"coverage": {"verdict": "incomplete", "reasons": ["3 samples missing"]}}}
                     if n == 2 else {}, "experiment": {"task": "press", "condition": cond, "participant": "p01",
                                                    "repetition": 1, "attempt": 1},
                     "notes": [{"t_ns": T0 + n * 10**10 + 10**9, "text": "fine", "kind": "note"},
                               {"t_ns": T0 + n * 10**10 + 2 * 10**9, "text": "slip", "kind": "marker"}],
                     **({"outcome": {"outcome": "redo", "reason": "moved"}} if n == 1 else {}),
                     **({"coverage": "incomplete"} if n == 2 else {})})  # as the coordinator writes it
    (folder / "session.json").write_text(json.dumps({"format": "handle-session", "version": 1, "session": "s1",
                                                     "runs": runs, "notes": []}))
    return str(folder)


def _digests(folder: str) -> dict[str, str]:
    out = {}
    for root, _, files in os.walk(folder):
        for f in files:
            if f.endswith((".xml", ".mcap")):
                with open(os.path.join(root, f), "rb") as fh:
                    out[os.path.join(root, f)] = hashlib.sha256(fh.read()).hexdigest()
    return out


def test_load_session_knows_each_runs_experiment(session_dir):
    s = load_session(session_dir)
    r = s.runs[2]
    assert r.name == "p01-press-hard-2" and r.dir == "run-002"
    assert (r.task, r.condition, r.participant, r.repetition) == ("press", "hard", "p01", 1)
    assert [(n.t_ns - T0, n.text) for n in r.notes] == [(2 * 10**10 + 10**9, "fine")]
    assert [m.text for m in r.markers] == ["slip"]
    assert r.verdict == "incomplete" and r.verdict_reasons == ["glove: 3 samples missing"]
    assert s.runs[1].verdict is None
    assert s.runs[1].outcome == "redo" and not s.runs[1].kept
    assert [x.number for x in s.select(condition="soft")] == [3]
    assert [x.number for x in s.select(condition=["soft", "hard"], kept_only=False)] == [1, 2, 3]
    t = session_table(session_dir)
    assert list(t["name"]) == ["p01-press-soft-1", "p01-press-hard-2", "p01-press-soft-3"]
    assert list(t["outcome"].fillna("")) == ["redo", "", ""] and list(t["markers"]) == [1, 1, 1]
    assert list(session_table(session_dir, condition="soft", kept_only=True)["run"]) == [3]


def test_labels_are_added_edited_removed_with_provenance_and_no_recording_byte_changes(session_dir):
    before = _digests(session_dir)
    a = add_label(session_dir, 2, "P3", T0 + 1, T0 + 10**9, by="alice", note="held")
    b = add_label(session_dir, 2, "P7", T0 + 10**9, T0 + 2 * 10**9, by="bob")
    assert (a.id, b.id) == (1, 2)
    edited = edit_label(session_dir, 2, 1, label="P4", end_ns=T0 + 5 * 10**8, by="carol")
    assert edited.label == "P4" and edited.edited_ns and edited.by == "alice"  # who made it stays
    remove_label(session_dir, 2, 2, by="alice", reason="wrong run")
    assert [(x.id, x.label, x.end_ns - T0) for x in read_labels(session_dir, 2)] == [(1, "P4", 5 * 10**8)]
    with open(os.path.join(session_dir, "run-002", "labels.json")) as f:
        doc = json.load(f)
    assert [(h["action"], h["id"], h["by"]) for h in doc["history"]] == \
        [("add", 1, "alice"), ("add", 2, "bob"), ("edit", 1, "carol"), ("remove", 2, "alice")]
    assert doc["history"][2]["before"]["label"] == "P3" and doc["history"][3]["reason"] == "wrong run"
    assert [x.label for x in load_session(session_dir).runs[2].labels] == ["P4"]
    assert _digests(session_dir) == before
    with pytest.raises(LabelError, match="end must come after"):
        add_label(session_dir, 2, "P1", T0 + 10, T0 + 5)
    with pytest.raises(LabelError, match="no label 9"):
        edit_label(session_dir, 2, 9, label="P1")
    with pytest.raises(LabelError, match="label"):
        add_label(session_dir, 2, "no spaces", T0, T0 + 5)


def _handle(*args: str) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "acq_console.main", *args], capture_output=True, text=True,
                          env={**os.environ, "PYTHONPATH": REPO}, timeout=60)


def test_handle_label_and_session_table_commands(session_dir):
    before = _digests(session_dir)
    out = _handle("label", "add", session_dir, "--run", "3", "contact", "--from", "0.5", "--to", "1.25", "--by", "dana")
    assert out.returncode == 0 and "label 1 'contact' 0.5..1.25 s added to run 3" in out.stdout, out.stderr
    out = _handle("label", "list", session_dir)
    assert "contact" in out.stdout and "0.500" in out.stdout and "1.250" in out.stdout and "by dana" in out.stdout
    lab = read_labels(session_dir, 3)[0]
    assert lab.start_ns == T0 + 3 * 10**10 + 5 * 10**8  # seconds from the run's scheduled start
    out = _handle("label", "add", session_dir, "--run", "3", "x", "--from", "2", "--to", "1")
    assert out.returncode == 1 and "error: a label's end must come after its start" in out.stderr
    out = _handle("session", "table", session_dir, "--condition", "soft", "--paths")
    assert out.stdout.split() == [os.path.join(session_dir, "run-003")]
    out = _handle("session", "table", session_dir)
    assert "p01-press-hard-2" in out.stdout and "p01-press-soft-1" not in out.stdout  # redone: left out
    out = _handle("session", "table", session_dir, "--all")
    assert "p01-press-soft-1" in out.stdout and "redo" in out.stdout
    assert _digests(session_dir) == before


def test_an_exported_nwb_session_is_valid_and_carries_the_experiment(session_dir, tmp_path):
    from pynwb import NWBHDF5IO, validate

    add_label(session_dir, 3, "P5", T0 + 3 * 10**10 + 10**9, T0 + 3 * 10**10 + 2 * 10**9, by="erin")
    out = _handle("session", "export", session_dir, "--nwb", str(tmp_path / "s1.nwb"))
    assert out.returncode == 0 and f"wrote {tmp_path / 's1.nwb'}" in out.stdout, out.stderr
    errors = validate(path=str(tmp_path / "s1.nwb"))
    assert list(errors) == []
    with NWBHDF5IO(str(tmp_path / "s1.nwb"), "r") as io:
        nwb = io.read()
        trials = nwb.trials.to_dataframe()
        assert list(trials["condition"]) == ["soft", "hard", "soft"] and list(trials["task"]) == ["press"] * 3
        assert list(trials["run_name"]) == ["p01-press-soft-1", "p01-press-hard-2", "p01-press-soft-3"]
        assert list(trials["outcome"]) == ["redo", "", ""] and list(trials["verdict"]) == ["", "incomplete", ""]
        assert trials["verdict_reasons"][1] == "glove: 3 samples missing"
        assert list(trials["start_time"]) == [0.0, 10.0, 20.0] and list(trials["stop_time"]) == [5.0, 15.0, 25.0]
        assert nwb.subject.subject_id == "p01" and nwb.session_id == "s1"
        notes = nwb.acquisition["notes"]
        assert list(notes.data[:]) == ["run 1: fine", "run 2: fine", "run 3: fine"]
        assert list(notes.timestamps[:]) == [1.0, 11.0, 21.0]
        assert list(nwb.acquisition["markers"].data[:]) == ["run 1: slip", "run 2: slip", "run 3: slip"]
        labels = nwb.intervals["labels"].to_dataframe()
        assert list(labels["label"]) == ["P5"] and list(labels["by"]) == ["erin"]
        assert list(labels["start_time"]) == [21.0] and list(labels["stop_time"]) == [22.0]
        glove = nwb.acquisition["run002_glove_joints"]
        rec = load_session(session_dir).runs[2]["glove"].streams["cyberglove/joints"]
        assert glove.data.shape == rec.values.shape and (glove.data[:] == rec.values).all()
    again = _handle("session", "export", session_dir, "--nwb", str(tmp_path / "s1.nwb"))
    assert again.returncode == 1 and "already exists" in again.stderr
    nowhere = _handle("session", "export", session_dir, "--nwb", str(tmp_path / "no" / "s1.nwb"))
    assert nowhere.returncode == 1 and "does not exist; make it first" in nowhere.stderr, nowhere.stderr
    assert "Traceback" not in nowhere.stderr and not (tmp_path / "no").exists()


def test_a_bids_motion_export_passes_the_bids_validator_and_pybids_reads_it(session_dir, tmp_path):
    from bids import BIDSLayout
    from bids_validator import BIDSValidator

    add_label(session_dir, 3, "P5", T0 + 3 * 10**10 + 10**9, T0 + 3 * 10**10 + 2 * 10**9, by="erin")
    root = tmp_path / "bids"
    out = _handle("session", "export", session_dir, "--bids", str(root))
    assert out.returncode == 0 and "files under" in out.stdout, out.stderr
    validator = BIDSValidator()
    ignored = {".bidsignore", *(root / ".bidsignore").read_text().split()}  # provenance the validator skips
    files = [os.path.join(d, f) for d, _, fs in os.walk(root) for f in fs if os.path.relpath(os.path.join(d, f), root) not in ignored]
    assert files and all(validator.is_bids("/" + os.path.relpath(f, root)) for f in files), files
    layout = BIDSLayout(str(root))
    motion = layout.get(suffix="motion", extension=".tsv")
    # the redone run 1 is not exported; runs 2 and 3 with their conditions as acq- entities
    assert sorted((f.entities["run"], f.entities["acquisition"], f.entities["task"], f.entities["tracksys"])
                  for f in motion) == [(2, "hard", "press", "cyberglove"), (3, "soft", "press", "cyberglove")]
    assert layout.get_subjects() == ["p01"]
    f3 = [f for f in motion if f.entities["run"] == 3][0]
    meta = layout.get_metadata(f3.path)
    assert meta["TaskName"] == "press" and meta["SamplingFrequency"] == 100.0 and meta["JNTANGChannelCount"] == 22
    rows = np.loadtxt(f3.path, delimiter="\t")
    from importers import align_recording

    rec = align_recording(load_session(session_dir).runs[3]["glove"]).streams["cyberglove/joints"]
    assert rows.shape == (len(rec), 23) and (rows[:, 1:] == rec.values).all()
    # latency: seconds from the run's start, on the coordinator timebase
    assert np.allclose(rows[:, 0], (rec.t_ns - (T0 + 3 * 10**10)) / 1e9, rtol=0, atol=1e-6)
    events = layout.get(suffix="events", extension=".tsv", run=3)[0].get_df()
    assert list(events["trial_type"]) == ["run", "note", "label", "marker"]
    assert list(events["value"]) == ["soft", "fine", "P5", "slip"] and list(events["onset"]) == [0.0, 1.0, 1.0, 2.0]


def test_the_experiment_command_checks_what_it_records(tmp_path):
    from acq_server.experiment_record import apply
    from acq_server.session import SessionManifest

    s = SessionManifest.open(str(tmp_path), "s1")
    s.new_run(1, "p01-a-x-1")
    assert apply(s, {"action": "protocol", "protocol": load_protocol("softness-reference").describe()}, 5)["name"] \
        == "softness-reference"
    assert apply(s, {"action": "outcome", "run": 1, "outcome": "kept"}, 6)["outcome"] == "kept"
    for bad, words in (({"action": "dance"}, "action"), ({"action": "outcome", "run": 1, "outcome": "maybe"}, "outcome"),
                       ({"action": "outcome", "run": 1, "outcome": "redo", "reason": "  "}, "reason is required"),
                       ({"action": "outcome", "run": 9, "outcome": "kept"}, "no run 9"),
                       ({"action": "skip", "item": 1, "name": "a/b", "reason": "x"}, "run name"),
                       ({"action": "skip", "item": 1, "name": "a", "meta": {"colour": 1}, "reason": "x"}, "colour"),
                       ({"action": "protocol", "protocol": {"name": "p", "secret": 1}}, "unknown protocol field"),
                       ({"action": "protocol", "protocol": {"name": "p", "title": "a\x07b"}}, "control")):
        with pytest.raises(HandleError, match=words):
            apply(s, bad, 7)
    assert s.run(1)["outcome"]["outcome"] == "kept" and "skipped" not in s.doc  # nothing changed by a refusal


def test_the_protocol_worlds_follow_the_runs_condition():
    from acq_synthetic.protocol_worlds import ProtocolView, make_condition_world, primitive_of_condition
    from formats.regions import RegionTable

    assert primitive_of_condition("P3") == primitive_of_condition("3") == primitive_of_condition("Primitive_3") == "Primitive_3"
    view = ProtocolView(seed=1)
    t = np.arange(0, 0.2, 0.002)
    rest = view.block("tekscan/pressure", t)
    view.control({"simulation": {"world": "hold"}, "condition": "P3", "seed": 2})
    held = view.block("tekscan/pressure", t + 10)
    regions = RegionTable.load()
    assert regions.region_means(rest.mean(axis=0, keepdims=True)).max() <= 10  # P7: no contact anywhere
    assert regions.region_means(held.mean(axis=0, keepdims=True)).max() > 10  # a grasp touches
    view.control({"simulation": {"world": "press"}, "condition": "hard"})
    assert {m.name for m in view.world.obj.materials} == {"hard"}
    for sim, cond, words in (({"world": "hold"}, "P9", "no grasp primitive"), ({"world": "press"}, "wood", "material"),
                             ({"world": "object", "materials": {}}, "a-b", "two materials"), ({}, "x", "world")):
        with pytest.raises(ValueError, match=words):
            make_condition_world(sim, cond)
