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


# -- a camera's live thumbnails (formats/camera/thumbnail.py) ------------------------------
def _jpeg(w: int, h: int) -> bytes:
    import io

    from PIL import Image

    rgb = np.zeros((h, w, 3), np.uint8)
    rgb[:, : w // 2] = 200  # left half light
    buf = io.BytesIO()
    Image.fromarray(rgb).save(buf, format="JPEG", quality=90)
    return buf.getvalue()


def test_a_large_frame_is_shrunk_to_a_jpeg_thumbnail_and_a_small_one_passes_as_it_is():
    import io

    from PIL import Image

    from formats.camera.frames import EncodedFrame
    from formats.camera.thumbnail import THUMB_SIZE, pack_live, thumbnail, unpack_live

    big = thumbnail(EncodedFrame("camera/color", 123, 7, _jpeg(640, 480), "jpeg"))
    assert (big.width, big.height, big.t_ns, big.seq) == (*THUMB_SIZE, 123, 7)
    img = np.asarray(Image.open(io.BytesIO(big.jpeg)))
    assert img.shape == (240, 320, 3) and img[:, :100].mean() > 150 and img[:, -100:].mean() < 50
    small_data = _jpeg(160, 120)
    small = thumbnail(EncodedFrame("camera/color", 5, 1, small_data, "jpeg"))
    assert small.jpeg == small_data and (small.width, small.height) == (160, 120)
    assert unpack_live(pack_live(big)) == big


def test_a_depth_frame_becomes_grey_and_h264_has_no_thumbnail_and_garbage_is_refused():
    import io

    from PIL import Image

    from acq_common.errors import FormatError
    from formats.camera.frames import EncodedFrame
    from formats.camera.thumbnail import DEPTH_FULL_MM, thumbnail, unpack_live

    depth = np.zeros((480, 640), np.uint16)
    depth[:, 320:] = DEPTH_FULL_MM * 2  # beyond full scale: white
    buf = io.BytesIO()
    Image.fromarray(depth).save(buf, format="PNG")
    th = thumbnail(EncodedFrame("camera/depth", 1, 1, buf.getvalue(), "png"))
    grey = np.asarray(Image.open(io.BytesIO(th.jpeg)))
    assert grey.ndim == 2 and grey.shape == (240, 320) and grey[:, :100].max() < 20 and grey[:, -100:].min() > 235
    assert thumbnail(EncodedFrame("camera/color", 1, 1, b"\x00\x00\x00\x01\x65", "h264")) is None
    with pytest.raises(FormatError, match="not a jpeg picture"):
        thumbnail(EncodedFrame("camera/color", 1, 9, b"\xff\xd8 not really", "jpeg"))
    with pytest.raises(FormatError, match="not a JPEG"):
        unpack_live(b"\x00" * 40)
    with pytest.raises(FormatError, match="shorter than its head"):
        unpack_live(b"\x00" * 4)
