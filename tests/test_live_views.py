"""The live views' pure parts: taxel images, named values, verdicts, option parsing."""

from __future__ import annotations

import numpy as np
import pytest

from acq_common.errors import ConfigError
from acq_console.cli import host_port
from acq_console.layout import lab_layout, parse_ids
from acq_console.views import active_stations, image_of, json_schema, named
from acq_console.watch import COMPLETE, INCOMPLETE, RECORDING, LabWatch, run_verdict


def test_cube_faces_are_laid_three_to_a_row_and_scaled_to_8_bits():
    values = np.zeros((6, 9), np.uint16)
    values[1, 4] = 4095  # white face, centre taxel
    values[3, 0] = 4095  # blue face, first taxel
    img = image_of("rubik/taxels", values)
    grid = np.frombuffer(img.data, np.uint8).reshape(img.height, img.width)
    assert (img.width, img.height) == (9, 6)
    assert grid[1, 3 + 1] == 255 and grid[3, 0] == 255 and grid.sum() == 2 * 255


def test_can_surface_is_unrolled_one_column_per_panel():
    values = np.zeros((10, 4), np.uint8)
    values[7, 2] = 255
    img = image_of("sensing_can/taxels", values)
    grid = np.frombuffer(img.data, np.uint8).reshape(img.height, img.width)
    assert (img.width, img.height) == (10, 4) and grid[2, 7] == 255 and grid.sum() == 255


def test_named_values_match_their_schema_and_nan_stations_are_left_out():
    pose = np.full((8, 7), np.nan)
    pose[0] = [1, 2, 3, 1, 0, 0, 0]
    doc = named("polhemus/pose", pose)
    assert doc["s1"]["x"] == 1 and doc["s2"]["x"] is None
    assert set(json_schema("polhemus/pose")["properties"]) == {"t_ns", "seq", *doc}
    assert [s for s, _ in active_stations(pose)] == [1]
    joints = named("cyberglove/joints", np.arange(1, 23))
    assert joints["thumb_rotation"] == 1 and len(joints) == 22


def _stopped(**client):
    return {"number": 1, "state": "stopped", "clients": {"a": {"started": True, "closed": "clean", "dropped": 0,
                                                               "parse_errors": 0, "counts": {"x/y": {"count": 5}},
                                                               **client}}}


@pytest.mark.parametrize("client, reason", [
    ({"dropped": 3}, "a: 3 samples dropped"),
    ({"parse_errors": 2}, "a: 2 parse errors"),
    ({"closed": "aborted", "reason": "client shut down"}, "a: files closed aborted (client shut down)"),
    ({"counts": {"x/y": {"count": 0}}}, "a: no samples of x/y"),
    ({"error": "files not reported closed"}, "a: files not reported closed"),
])
def test_a_stopped_run_is_incomplete_with_each_reason(client, reason):
    v = run_verdict(_stopped(**client))
    assert v["verdict"] == INCOMPLETE and v["reasons"] == [reason]


def test_a_clean_run_is_complete_and_the_coordinators_verdict_wins():
    assert run_verdict(_stopped())["verdict"] == COMPLETE
    theirs = {**_stopped(dropped=5), "coverage": "complete"}  # the coordinator's verdict wins
    assert run_verdict(theirs) == {"verdict": "complete", "reasons": [], "by": "coordinator"}
    judged = {**_stopped(), "coverage": "incomplete"}
    judged["clients"]["a"]["coverage"] = {"verdict": "incomplete", "reasons": ["first sample 0.4 s late"],
                                          "streams": {"x/y": {"reasons": ["gap 1.2 s"]}}}
    assert run_verdict(judged)["reasons"] == ["a: first sample 0.4 s late; x/y: gap 1.2 s"]


def test_live_warnings_count_from_the_start_of_the_run():
    w = LabWatch(clock=lambda: 1)
    w.on_presence("a", True)
    w.on_status("a", {"dropped": 7, "parse_errors": 0})  # before the run: not this run's
    run = {"number": 2, "name": "", "state": "running", "clients": {"a": {"started": True}}, "notes": []}
    w.on_coord({"session": "s", "run": run, "recent_runs": [], "clients": {}}, "")
    assert w.current_verdict()["verdict"] == RECORDING
    w.on_status("a", {"dropped": 9, "parse_errors": 0})
    w.on_coord({"session": "s", "run": run, "recent_runs": [], "clients": {}}, "")
    assert w.current_verdict()["reasons"] == ["a: 2 samples dropped"]
    assert any(e.level == "warning" and "2 samples dropped" in e.text for e in w.take_events())
    w.on_presence("a", False)
    assert "a: lost" in w.current_verdict()["reasons"]


def test_host_port_and_ids_are_checked():
    assert host_port("0.0.0.0:8765", "--foxglove") == ("0.0.0.0", 8765)
    for bad in ("8765", "host:", "host:99999", ":80"):
        with pytest.raises(ConfigError, match="HOST:PORT"):
            host_port(bad, "--foxglove")
    assert parse_ids("rubik=cube")["rubik"] == "cube"
    with pytest.raises(ConfigError, match="DEVICE=ID"):
        parse_ids("lsl=x")
    assert '"/cube/rubik/taxels/image"' in lab_layout(parse_ids("rubik=cube"))
    assert '"/front/camera/color/image"' in lab_layout(parse_ids("camera=front"))  # the camera's pictures
