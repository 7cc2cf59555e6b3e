"""Replay of camera recordings of several streams: a stereo pair (two colour streams) and an
RGB-D camera (colour JPEG + 16-bit PNG depth), each recorded by one camera client from two
simulated cameras in the local lab, played back through one simulated camera per stream
and checked stream by stream, frame by frame, and pair by pair."""

import io
import os
import shutil

import numpy as np
import pytest

from acq_common.errors import ReplayError
from formats.camera import CameraHeader
from formats.camera.files import CameraFiles
from formats.camera.frames import EncodedFrame
from formats.camera.pairing import pair
from importers import load_session
from replay.lab import LocalLab
from replay.recorded_frames import load_replayable
from replay.session_replay import format_checks, replay_session

SIZE = "320x240"
SECONDS = 3.0
CID = "cam"
KINDS = {"stereo": ("mjpeg,mjpeg", ("camera/left", "camera/right")),
         "rgbd": ("mjpeg,z16", ("camera/color", "camera/depth"))}


@pytest.fixture(scope="module", params=sorted(KINDS))
def multi_camera_session(request, tmp_path_factory):
    """(kind, session folder): one camera client of two simulated cameras, one run recorded and collected."""
    formats, names = KINDS[request.param]
    folder = tmp_path_factory.mktemp(request.param)
    with LocalLab(str(folder), ids={CID: "camera"}, sources={CID: [None, None]}, sim_options={CID: {"size": SIZE}},
                  client_options={CID: {"format": formats}}) as lab:
        assert len(lab.clients[CID].simulators) == 2  # one simulated camera per node, each a process of its own
        stopped = lab.record(SECONDS, name=request.param)["stop"]["clients"][CID]
        lab.collect()
        session = lab.session_dir
    assert stopped["closed"] == "clean" and stopped["coverage"]["verdict"] == "complete", stopped
    assert list(load_session(session)[1].cameras[CID].streams) == list(names)
    return request.param, session


@pytest.mark.slow
def test_a_multi_stream_camera_recording_replays_every_stream_frame_by_frame(multi_camera_session, tmp_path, busy):
    """At the recorded speed with two busy processes; faster, a depth node asks the client for more
    frames than a loaded host encodes in time, which the check reports (docs/demo-and-replay.md)."""
    speed = 1
    kind, session = multi_camera_session
    names = KINDS[kind][1]
    result = replay_session(session, str(tmp_path / "out"), speed=speed, check=True, out=io.StringIO())
    table = format_checks(result.checks)
    assert [c.stream for c in result.checks] == [*names, f"{names[0]} ~ {names[1]}"], table
    assert result.ok, "\n".join(p for c in result.checks for p in c.problems) + "\n" + table
    original = load_session(session)[1].cameras[CID]
    replayed_run = load_session(result.session_dir)[result.runs[-1]]
    assert replayed_run.verdict == "complete", replayed_run.verdict_reasons
    replayed = replayed_run.cameras[CID]
    assert list(replayed.streams) == list(names)  # the same streams, in the same order
    for name in names:
        a, b = original.streams[name], replayed.streams[name]
        assert len(a) >= 60 and len(b) == len(a), (name, len(a), len(b))
        assert np.array_equal(a.seq, b.seq), name
        if name == "camera/depth":  # served as Z16 and encoded again by the client: the same pixels
            assert replayed.header.sensors[name]["pixel_format"] == "Z16"
            assert all(np.array_equal(a.picture(i), b.picture(i)) for i in range(len(a))), name
            assert a.picture(0).dtype == np.uint16
        else:
            assert all(a.encoded(i).data == b.encoded(i).data for i in range(len(a))), name
        spacing = np.diff(b.t_ns) - np.diff(a.t_ns) / speed
        assert np.percentile(np.abs(spacing), 99) < 2_000_000, (name, np.percentile(np.abs(spacing), [50, 99, 100]))
    # the streams' frames pair as they did: the time between a pair's frames is the original's / speed
    pairing = result.checks[-1]
    assert pairing.pairing is not None and pairing.original == pairing.replayed >= 60, table
    assert f"pairing 1 {CID} {names[0]} ~ {names[1]}: original {pairing.original} pairs" in table
    period = int(1e9 / 30)
    ia, ib, diff = pair(original.streams[names[0]].t_ns, original.streams[names[1]].t_ns, period)
    ja, jb, new_diff = pair(replayed.streams[names[0]].t_ns, replayed.streams[names[1]].t_ns, round(period / speed))
    assert len(ja) == len(ia)
    assert np.percentile(np.abs(new_diff - diff / speed), 99) < 2_000_000


@pytest.mark.slow
def test_a_truncated_multi_stream_recording_is_refused_clearly(multi_camera_session, tmp_path):
    kind, session = multi_camera_session
    run = tmp_path / "run-001"
    shutil.copytree(os.path.join(session, "run-001"), run)
    mcap = run / f"{CID}.mcap"
    data = mcap.read_bytes()
    mcap.write_bytes(data[: len(data) // 2])  # cut in the middle of a frame: a file damaged, not just short
    with pytest.raises(ReplayError, match=rf"cannot replay .*{CID}\.(mcap|xml)"):
        replay_session(str(run), str(tmp_path / "out"), check=True, out=io.StringIO())


def _write(tmp_path, streams, frames, sensors) -> str:
    header = CameraHeader(device="camera", streams=list(streams), sensors=sensors, device_info={})
    with CameraFiles(tmp_path / "cam", header) as files:
        for f in frames:
            files.write(f)
    return files.paths[".mcap"]


def _png(picture: np.ndarray) -> bytes:
    from PIL import Image

    buf = io.BytesIO()
    Image.fromarray(picture).save(buf, format="PNG")
    return buf.getvalue()


def _jpeg() -> bytes:
    from PIL import Image

    buf = io.BytesIO()
    Image.fromarray(np.zeros((8, 8, 3), np.uint8)).save(buf, format="JPEG")
    return buf.getvalue()


def _sensor(encoding: str) -> dict:
    return {"encoding": encoding, "width": 8, "height": 8, "fps": 30.0}


def test_a_depth_stream_whose_frames_are_not_16_bit_is_refused_with_the_reason(tmp_path):
    eight_bit = _png(np.zeros((8, 8), np.uint8))
    frames = [f for k in range(3) for f in (EncodedFrame("camera/color", k * 33_000_000, k, _jpeg(), "jpeg", 0),
                                           EncodedFrame("camera/depth", k * 33_000_000, k, eight_bit, "png", 0))]
    path = _write(tmp_path, ("camera/color", "camera/depth"), frames,
                  {"camera/color": _sensor("jpeg"), "camera/depth": _sensor("png")})
    with pytest.raises(ReplayError, match=r"camera/depth frame 0 .* not 16-bit depth"):
        load_replayable(path)


def test_a_stereo_recording_with_a_stream_without_frames_is_refused(tmp_path):
    frames = [EncodedFrame("camera/left", k * 33_000_000, k, _jpeg(), "jpeg", 0) for k in range(3)]
    path = _write(tmp_path, ("camera/left", "camera/right"), frames,
                  {"camera/left": _sensor("jpeg"), "camera/right": _sensor("jpeg")})
    with pytest.raises(ReplayError, match=r"no frames to replay in camera/right"):
        load_replayable(path)


def test_an_h264_stream_is_refused_with_the_reason(tmp_path):
    frames = [EncodedFrame("camera/color", k * 33_000_000, k, b"\x00\x00\x00\x01\x65", "h264", 0, True)
              for k in range(3)]
    path = _write(tmp_path, ("camera/color",), frames, {"camera/color": _sensor("h264")})
    with pytest.raises(ReplayError, match=r"H\.264 frames: serving them would decode and encode"):
        load_replayable(path)


def test_a_recording_whose_streams_a_client_would_name_otherwise_is_refused(tmp_path):
    frames = [EncodedFrame("camera/left", k * 33_000_000, k, _jpeg(), "jpeg", 0) for k in range(3)]
    path = _write(tmp_path, ("camera/left",), frames, {"camera/left": _sensor("jpeg")})
    with pytest.raises(ReplayError, match=r"records camera/color"):
        load_replayable(path)
