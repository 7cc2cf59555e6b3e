"""Camera recordings: frames as foxglove.CompressedImage in the MCAP, the per-frame index in
the XML, both read back, checked by ``handle validate``/``inspect``, opened by the mcap
library with every frame decoded, and a SIGKILL losing at most the last second."""

from __future__ import annotations

import io
import os
import signal
import subprocess
import sys
import time

import numpy as np
import pytest
from PIL import Image

import formats
from acq_console.main import main
from formats.camera import CameraHeader, EncodedFrame
from formats.camera.files import CameraFiles, validate
from formats.camera.mcap_read import FramesMcapReader
from formats.camera.xml_index import FramesXmlReader, rows

W, H = 64, 48
T0 = 1_700_000_000_000_000_000
PERIOD = 33_333_333


def picture(i: int) -> np.ndarray:
    img = np.zeros((H, W, 3), np.uint8)
    img[:, :, 0] = (np.arange(W) * 4 + i) % 256
    img[:, :, 1] = i % 256
    return img


def depth(i: int) -> np.ndarray:
    return ((np.arange(H * W).reshape(H, W) * 7 + i * 1000) % 65000).astype(np.uint16)


def encode(arr: np.ndarray, fmt: str) -> bytes:
    buf = io.BytesIO()
    Image.fromarray(arr).save(buf, format=fmt)
    return buf.getvalue()


def header(**kw) -> CameraHeader:
    return CameraHeader(device="camera", streams=["camera/color", "camera/depth"], client_id="cam",
                        sensors={"camera/color": {"encoding": "jpeg", "width": W, "height": H},
                                 "camera/depth": {"encoding": "png", "width": W, "height": H}},
                        device_info={"driver": "test", "card": "pictures"}, **kw)


def frames(n: int, skip: tuple[int, ...] = ()) -> list[EncodedFrame]:
    out = []
    for i in range(n):
        if i in skip:
            continue
        t = T0 + i * PERIOD
        out.append(EncodedFrame("camera/color", t, i, encode(picture(i), "JPEG"), "jpeg", t + 2_000_000))
        out.append(EncodedFrame("camera/depth", t, i, encode(depth(i), "PNG"), "png", t + 3_000_000))
    return out


def record(tmp_path, n=20, skip=()) -> tuple[dict[str, str], list[EncodedFrame]]:
    fs = frames(n, skip)
    with CameraFiles(tmp_path / "cam", header(), background_flush=False) as cf:
        for f in fs:
            cf.write(f)
    return cf.paths, fs


def test_both_files_hold_every_frame_and_agree(tmp_path):
    paths, fs = record(tmp_path)
    with FramesMcapReader(paths[".mcap"]) as r:
        got = list(r.frames())
        assert r.footer.closed == "clean" and r.header.device_info["card"] == "pictures"
    assert [(f.stream, f.t_ns, f.seq, f.data, f.read_ns) for f in got] == \
           [(f.stream, f.t_ns, f.seq, f.data, f.read_ns) for f in fs]
    idx = FramesXmlReader(paths[".xml"]).index()
    for name in ("camera/color", "camera/depth"):
        np.testing.assert_array_equal(idx[name].rows, rows(f for f in fs if f.stream == name))
    assert validate(paths[".mcap"]) == [] and validate(paths[".xml"]) == []
    assert formats.detect_format(paths[".xml"]) == "frames-xml"
    assert formats.detect_format(paths[".mcap"]) == "frames-mcap"


def test_mcap_library_reads_every_frame_and_each_decodes(tmp_path):
    from mcap.reader import make_reader
    from mcap_ros2.decoder import DecoderFactory

    paths, fs = record(tmp_path, n=12)
    with open(paths[".mcap"], "rb") as f:
        reader = make_reader(f, decoder_factories=[DecoderFactory()])
        assert reader.get_summary().statistics.message_count == len(fs)
        got = list(reader.iter_decoded_messages())
    assert len(got) == len(fs)
    for (schema, channel, message, msg), want in zip(got, fs):
        assert schema.name == "foxglove_msgs/msg/CompressedImage" and schema.encoding == "ros2msg"
        assert channel.topic == "/" + want.stream and message.log_time == want.t_ns
        assert msg.timestamp.sec * 10**9 + msg.timestamp.nanosec == want.t_ns and msg.format == want.encoding
        img = np.asarray(Image.open(io.BytesIO(bytes(msg.data))))
        if want.stream == "camera/depth":
            np.testing.assert_array_equal(img, depth(want.seq))  # 16-bit PNG: lossless
        else:
            assert img.shape == (H, W, 3)
            assert np.abs(img.astype(int) - picture(want.seq)).mean() < 8  # JPEG: lossy


def test_inspect_and_validate_know_frames(tmp_path, capsys):
    paths, _ = record(tmp_path, n=30, skip=(10, 11, 12))
    for p in paths.values():
        assert main(["validate", p]) == 0
        assert main(["inspect", p]) == 0
        out = capsys.readouterr().out
        assert "camera recording" in out and "27 frames" in out and "dropped 3 (1 gaps)" in out


def test_a_damaged_frame_is_reported_against_the_index(tmp_path, capsys):
    paths, fs = record(tmp_path, n=10)
    data = bytearray(open(paths[".mcap"], "rb").read())
    at = data.find(fs[8].data) + len(fs[8].data) // 2  # a byte inside one colour frame's JPEG
    data[at] ^= 0xFF
    open(paths[".mcap"], "wb").write(bytes(data))
    problems = validate(paths[".mcap"])
    assert any("CRC" in p for p in problems)
    assert main(["validate", paths[".xml"]]) == 1
    err = capsys.readouterr().err
    assert "not in cam.mcap" in err and "NOT valid" in err
    with pytest.raises(formats.CorruptRecordingError):
        list(FramesMcapReader(paths[".mcap"]).frames())


WRITER = r"""
import sys, time
sys.path.insert(0, sys.argv[2])
from tests.test_camera_files import header, frames
from formats.camera.files import CameraFiles
cf = CameraFiles(sys.argv[1], header())
colour = frames(1)[0]
for seq in range(100_000):
    colour.t_ns, colour.seq = time.time_ns(), seq
    cf.write(colour)
    print(seq, time.time_ns(), flush=True)
    time.sleep(0.01)
"""


def test_sigkill_loses_at_most_the_last_second(tmp_path):
    stem = tmp_path / "cam"
    root = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
    p = subprocess.Popen([sys.executable, "-c", WRITER, str(stem), root], stdout=subprocess.PIPE, text=True)
    written = []
    try:
        for line in p.stdout:
            written.append(tuple(map(int, line.split())))
            if len(written) >= 250:  # a few seconds of frames, so several flushes happened
                break
        killed = time.time_ns()
        p.send_signal(signal.SIGKILL)
    finally:
        p.kill()
        p.wait()
    must = {seq for seq, at in written if at < killed - 1_000_000_000}
    assert len(written) == 250, "the writer ended early"
    assert must
    with FramesMcapReader(str(stem) + ".mcap", strict=True) as r:
        in_mcap = {f.seq for f in r.frames()}
        assert r.footer is None
    in_xml = {int(q) for q in FramesXmlReader(str(stem) + ".xml").index()["camera/color"].rows["seq"]}
    assert must <= in_mcap and must <= in_xml
    assert any("no footer" in p for p in validate(str(stem) + ".xml"))
    assert any("no footer" in p for p in validate(str(stem) + ".mcap"))


def test_tools_of_samples_refuse_a_camera_recording_clearly(tmp_path, capsys):
    import importers

    paths, _ = record(tmp_path, n=3)
    for p in paths.values():
        with pytest.raises(formats.FormatError, match="a camera recording"):
            importers.load(p)
        assert main(["convert", p, str(tmp_path / "out.xml")]) == 1
        assert "a camera recording (encoded frames): handle convert does not take frames" in capsys.readouterr().err
    assert not (tmp_path / "out.xml").exists()


def test_frames_by_time_read_lazily(tmp_path):
    from importers.frames import load_frames

    paths, fs = record(tmp_path, n=12)
    for p in paths.values():
        series = load_frames(p)
        colour, depth_s = series["camera/color"], series["camera/depth"]
        assert len(colour) == len(depth_s) == 12
        np.testing.assert_array_equal(depth_s.frame_at(T0 + 5 * PERIOD + PERIOD // 2), depth(5))  # lossless
        assert np.abs(colour.frame_at(T0 + 7 * PERIOD).astype(int) - picture(7)).mean() < 8
        assert [t for t, _ in colour] == [f.t_ns for f in fs if f.stream == "camera/color"]
        with pytest.raises(KeyError, match="no frame at or before"):
            colour.frame_at(T0 - 1)
