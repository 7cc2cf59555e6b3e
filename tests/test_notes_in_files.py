"""Notes and markers reach every client's files of the run (XML events and MCAP events), each
stamped at the coordinator's instant converted with that client's measured offset: mapped back
onto the coordinator timebase, a client whose clock is 300 ms ahead puts it at the same instant
as the other, within the clock bound. ``load_session`` gives the same notes, and the files'
notes when the manifest is gone."""

from __future__ import annotations

import json
import os
import shutil

from importers import load, load_session
from importers.align import fit_clock
from tests.support.zenoh_router import handle, lab, procs, wait_until  # noqa: F401  (fixtures)

CLIENTS = {"left": 0, "ahead": 300}  # client id -> its clock's offset (ms ahead)


def _status(lab) -> dict:
    code, out, err = handle("status", "--connect", lab.endpoint, "--json")
    assert code == 0, err
    return json.loads(out)


def _samples(lab, cid) -> int:
    st = (_status(lab)["clients"].get(cid) or {}).get("status") or {}
    return sum(c["count"] for c in ((st.get("run") or {}).get("counts") or {}).values())


def test_notes_and_markers_are_in_every_clients_files_on_the_coordinator_timebase(lab, tmp_path):
    lab.start_server()
    lab.start_client("left")
    lab.start_client("ahead", "--simulate-clock-offset-ms", "300")
    for cid in CLIENTS:
        wait_until(lambda: ((_status(lab)["clients"].get(cid, {}).get("status") or {}).get("clock") or {}).get(
            "offset_ns") is not None, 15, f"an offset estimate of {cid}")
    assert handle("run", "start", "--connect", lab.endpoint, "--name", "pour", "--at", "+0.3s")[0] == 0
    wait_until(lambda: all(_samples(lab, c) > 20 for c in CLIENTS), 15, "samples written by both clients")
    code, out, err = handle("run", "note", "--connect", lab.endpoint, "spilled at the rim")
    assert code == 0 and "note added to run 1" in out, err
    code, out, err = handle("run", "mark", "--connect", lab.endpoint, "slip")
    assert code == 0 and "marker 'slip' added to run 1" in out, err
    wait_until(lambda: all(_samples(lab, c) > 60 for c in CLIENTS), 15, "more samples")
    assert handle("run", "stop", "--connect", lab.endpoint, "--at", "+0.3s")[0] == 0
    with open(os.path.join(lab.server_dir, "s1", "session.json")) as f:
        run = json.load(f)["runs"][0]
    notes = {n["text"]: n for n in run["notes"]}
    assert notes["spilled at the rim"]["kind"] == "note" and notes["slip"]["kind"] == "marker"
    assert all(n["delivered"] == {c: "ok" for c in sorted(CLIENTS)} for n in notes.values()), run["notes"]
    for cid, ahead_ms in CLIENTS.items():
        bound = run["clients"][cid]["clock"]["error_ns"]
        for sfx in ("xml", "mcap"):
            rec = load(os.path.join(lab.client_dir(cid), "s1", "run-001", f"{cid}.{sfx}"))
            events = {e.text: e for e in rec.events if e.kind in ("note", "marker")}
            assert set(events) == set(notes), (cid, sfx, rec.events)
            code, out, _ = handle("inspect", rec.path)
            assert code == 0 and "events     2" in out and "spilled at the rim" in out and "marker" in out
            fit = fit_clock(rec.clock)
            for text, n in notes.items():
                e = events[text]
                assert e.kind == n["kind"]
                first = min(int(s.t_ns[0]) for s in rec.streams.values() if len(s))
                last = max(int(s.t_ns[-1]) for s in rec.streams.values() if len(s))
                assert first < e.t_ns < last, f"{cid}.{sfx}: the note is not inside the recording"
                # the client's clock is ahead: the stamp in its file is ahead too ...
                assert abs((e.t_ns - n["t_ns"]) - ahead_ms * 1_000_000) < 50_000_000
                # ... and mapped onto the coordinator timebase it is the coordinator's instant
                mapped = e.t_ns + fit.offset_ns + fit.drift * (e.t_ns - fit.t_ref_ns)
                assert abs(mapped - n["t_ns"]) <= 2 * bound + 1_000_000, (cid, sfx, mapped - n["t_ns"], bound)

    assert handle("collect", "--connect", lab.endpoint)[0] == 0
    session = load_session(os.path.join(lab.server_dir, "s1"))
    r = session.runs[1]
    assert r.name == "pour" and [n.text for n in r.notes] == ["spilled at the rim"] and \
        [m.text for m in r.markers] == ["slip"]
    assert r.notes[0].t_ns == notes["spilled at the rim"]["t_ns"] and r.notes[0].source == "session.json"

    # without the manifest the notes come from the files, mapped onto the coordinator timebase
    copy = tmp_path / "s1-copy"
    shutil.copytree(os.path.join(lab.server_dir, "s1"), copy)
    os.remove(copy / "session.json")
    r = load_session(copy).runs[1]
    assert r.name == "pour" and [n.text for n in r.notes] == ["spilled at the rim"]
    assert [m.text for m in r.markers] == ["slip"] and r.notes[0].source.startswith("file ")
    bound = max(run["clients"][c]["clock"]["error_ns"] for c in CLIENTS)
    assert abs(r.notes[0].t_ns - notes["spilled at the rim"]["t_ns"]) <= 2 * bound + 1_000_000
