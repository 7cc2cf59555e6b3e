"""The simulated camera and the camera driver: frames stamped from the camera's own clock
against the simulator's truth (read back from the timecode burned into each picture), drops
from sequence numbers, reconnect and refusal of another camera, and a run recorded by
``handle client camera`` through the coordinator."""

from __future__ import annotations

import io
import itertools
import os
import re
import socket
import threading
import time

import numpy as np
import pytest
from PIL import Image

from acq_clients.devices import open_device
from acq_clients.devices.base import DeviceState
from acq_common.errors import DeviceOptionError
from acq_synthetic import timecode
from formats.camera.files import validate
from formats.camera.mcap_read import FramesMcapReader
from formats.camera.xml_index import FramesXmlReader
from replay.cli import read_truth
from replay.sim_camera import CameraSimulator
from replay.simulators import open_simulator
from tests.support.zenoh_router import handle, lab, procs  # noqa: F401 (fixtures)
from tests.test_coordinator import _wait_state
from tests.test_simulate_cli import simulate  # noqa: F401 (fixture)

SIZE = "320x240"


def decoded(frame) -> tuple[int, int]:
    """(true t_ns, seq) burned into a recorded frame."""
    img = np.asarray(Image.open(io.BytesIO(frame.data)))
    return timecode.read(img, high=4000 if img.dtype == np.uint16 else 255)


def read_for(dev, seconds: float) -> list:
    out, end = [], time.monotonic() + seconds
    while time.monotonic() < end:
        out += dev.read(0.1)
    return out + dev.release_held()


@pytest.fixture
def sim():
    s = open_simulator("camera", keep_truth=True, rate_hz=30, size=SIZE).start()
    yield s
    s.stop()


# mjpeg long enough for the device clock's fit to span several of its bins' windows (a run's
# first seconds); the other formats check their encoding and the stamps' source
@pytest.mark.parametrize(("fmt", "seconds"), [("mjpeg", 8.0), ("yuyv", 2.5), ("z16", 2.5)])
def test_frames_are_stamped_from_the_camera_clock_against_truth(sim, fmt, seconds, busy):
    dev = open_device("camera", address=sim.address, format=fmt, size=SIZE, fps=30)
    try:
        dev.start()
        frames = read_for(dev, seconds)
    finally:
        dev.close()
    # every frame the camera skipped (a slot it could not render in time, on a loaded machine)
    # is a dropped frame, counted from the sequence numbers
    assert len(frames) >= 60 and dev.stats.dropped == sim.skipped
    truth = dict(map(tuple, read_truth_list(sim)))
    err, read_err = [], []
    for f in frames:
        t_true, seq = decoded(f)
        assert seq == f.seq and truth[seq] == t_true
        err.append(f.t_ns - t_true)
        read_err.append(f.t_read_ns - t_true)
    err = np.abs(np.array(err))
    # The stamp comes from the camera's timestamp through the device clock, not from when the
    # frame was read: with two busy processes the reads lag, the stamps do not.
    if fmt == "mjpeg":
        assert np.percentile(err, 99) < 1_000_000, np.percentile(err, [50, 99, 100])
    assert np.median(err) < np.median(np.abs(read_err))
    assert frames[0].stream == ("camera/depth" if fmt == "z16" else "camera/color")


def read_truth_list(sim: CameraSimulator) -> list[tuple[int, int]]:
    return list(sim.truth)


def frames_around(sim, fmt: str, fault, before_s: float = 0.5, after_s: float = 0.5):
    """(the device, its frames) read from ``sim`` for ``before_s``, then ``fault()``, then ``after_s``."""
    dev = open_device("camera", address=sim.address, format=fmt, size=SIZE, fps=30)
    try:
        dev.start()
        frames = read_for(dev, before_s)
        fault()
        frames += read_for(dev, after_s)
    finally:
        dev.close()
    return dev, frames


def test_a_skipped_sequence_number_is_a_drop(sim):
    dev, frames = frames_around(sim, "mjpeg", lambda: sim.drop_frames(5))
    assert dev.stats.dropped == 5
    assert [b.seq - a.seq for a, b in itertools.pairwise(frames) if b.seq - a.seq != 1] == [6]


@pytest.mark.parametrize("fmt", ["mjpeg", "yuyv"])
def test_a_buffer_filled_in_part_is_rejected_and_counted_and_no_whole_frame_is_lost(sim, fmt):
    """A camera hands over a buffer cut short as it does a whole one: its frame is rejected with
    the reason, not stored as a picture, and every whole frame around it is kept."""
    dev, frames = frames_around(sim, fmt, lambda: sim.damage_frames(3), 0.4, 0.6)
    reason = "jpeg" if fmt == "mjpeg" else "length"
    assert dev.stats.rejected == {reason: 3}, dev.stats
    assert "frame rejected" in dev.stats.last_error and "bytes" in dev.stats.last_error
    seqs = [f.seq for f in frames]
    gap = [b - a for a, b in itertools.pairwise(seqs) if b - a != 1]
    assert gap == [4], seqs  # the three damaged ones, and no other
    assert dev.stats.dropped == 0  # received, refused: not lost on the link
    assert all(decoded(f)[1] == f.seq for f in frames)  # every stored frame is a whole picture


def test_reconnect_after_the_camera_went_away_and_another_camera_is_refused(sim):
    dev = open_device("camera", address=sim.address, format="mjpeg", size=SIZE, fps=30)
    port = int(sim.address.rsplit(":", 1)[1])
    try:
        dev.start()
        assert read_for(dev, 0.5)
        sim.drop_client()
        deadline = time.monotonic() + 10
        while time.monotonic() < deadline and dev.state != DeviceState.LOST:
            dev.read(0.1)
        assert dev.state == DeviceState.LOST
        frames = []
        while time.monotonic() < deadline and not frames:
            frames = dev.read(0.1)
        assert frames and dev.stats.reconnects == 1
        kinds = [e["kind"] for e in dev.pop_events()]
        assert kinds == ["device_lost", "device_reconnected"]
        sim.stop()  # unplugged, and another camera answers at the same address
        other = CameraSimulator.open(url=f"tcp://127.0.0.1:{port}", rate_hz=30, size=SIZE, serial="OTHER-2").start()
        try:
            deadline = time.monotonic() + 10
            while time.monotonic() < deadline and not any(e["kind"] == "device_refused" for e in dev.events):
                assert not dev.read(0.1) or dev.state != DeviceState.LOST
            refused = [e for e in dev.pop_events() if e["kind"] == "device_refused"]
            assert refused and refused[0]["detail"]["found"]["serial"] == "OTHER-2"
            assert dev.state == DeviceState.LOST
        finally:
            other.stop()
    finally:
        dev.close()


def test_bad_options_are_refused_clearly(sim):
    with pytest.raises(DeviceOptionError, match="format"):
        open_device("camera", address=sim.address, format="h265")
    with pytest.raises(DeviceOptionError, match="640x480"):
        open_device("camera", address=sim.address, size="big")
    with pytest.raises(DeviceOptionError, match="width 100"):
        open_device("camera", address=sim.address, size="100x100")


def test_client_records_a_run_of_the_simulated_camera(lab, simulate, tmp_path):
    truth_file = tmp_path / "truth.csv"
    sp = simulate("camera", "--rate", "30", "--option", f"size={SIZE}", "--option", "scene=softness",
                  "--truth", str(truth_file))
    address = sp.wait_for(r"camera simulator on (tcp://\S+)").group(1)
    command = sp.wait_for(r"connect with: (.*)").group(1)
    assert command.startswith(f"handle client camera --device {address} --size {SIZE} --fps 30")
    lab.start_server()
    cid = "cam"
    client = lab.start(["client", "camera", "--id", cid, "--connect", lab.endpoint, "--data", lab.client_dir(cid),
                        "--device", address, "--format", "mjpeg", "--size", SIZE, "--fps", "30"],
                       str(tmp_path / "cam.log"))
    client.wait_log("connected, device")
    _wait_state(lab, cid, "idle")
    assert handle("run", "start", "--connect", lab.endpoint, "--at", "+0.5s")[0] == 0
    _wait_state(lab, cid, "recording")
    code, out, err = handle("run", "stop", "--connect", lab.endpoint, "--at", "+2.5s")
    assert code == 0, out + err
    assert "closed clean" in out and " complete " in out, out
    assert sp.interrupt() == 0
    folder = os.path.join(lab.client_dir(cid), "s1", "run-001")
    xml, mcap = os.path.join(folder, f"{cid}.xml"), os.path.join(folder, f"{cid}.mcap")
    assert validate(xml) == [] and validate(mcap) == []
    with FramesMcapReader(mcap) as r:
        frames = list(r.frames())
        assert r.header.device_info["serial"] == "SIMCAM-0001" and r.footer.closed == "clean"
    index = FramesXmlReader(xml).index()["camera/color"].rows
    assert len(frames) == len(index) >= 50
    truth = dict(map(tuple, read_truth(str(truth_file)).tolist()))
    err = []
    for f in frames:
        t_true, seq = decoded(f)
        assert seq == f.seq and truth[seq] == t_true
        err.append(abs(f.t_ns - t_true))
    assert np.median(err) < 1_000_000
    code, out, _ = handle("inspect", xml)
    assert code == 0 and re.search(r"camera/color\s+\d+ frames", out) and "dropped 0" in out


def test_h264_frames_decode_one_per_camera_frame_with_key_frames(sim, tmp_path):
    import av
    from mcap.reader import make_reader

    from formats.camera import CameraHeader
    from formats.camera.files import CameraFiles

    dev = open_device("camera", address=sim.address, format="mjpeg", size=SIZE, fps=30, encode="h264", gop=10)
    try:
        dev.start()
        frames = read_for(dev, 2.0)
    finally:
        dev.close()
    assert len(frames) >= 40 and {f.encoding for f in frames} == {"h264"}
    assert frames[0].key and [f.seq for f in frames if f.key] == [s for s in range(frames[0].seq, frames[-1].seq + 1, 10)]
    header = CameraHeader(device="camera", streams=dev.streams, sensors=dev.sensors, device_info=dev.info)
    with CameraFiles(tmp_path / "cam", header) as files:
        for f in frames:
            files.write(f)
    assert validate(files.paths[".xml"]) == [] and validate(files.paths[".mcap"]) == []
    with FramesMcapReader(files.paths[".mcap"]) as r:  # key frames known from the bytes alone
        assert [f.key for f in r.frames()] == [f.key for f in frames]
    decoder = av.CodecContext.create("h264", "r")
    truth = dict(sim.truth)
    with open(files.paths[".mcap"], "rb") as fh:
        reader = make_reader(fh)
        assert {s.name for s in reader.get_summary().schemas.values()} == {"foxglove_msgs/msg/CompressedVideo"}
        n = 0
        for _, _, message in reader.iter_messages():
            f = frames[n]
            pictures = decoder.decode(av.Packet(bytes(FramesMcapReader._message_data(message.data))))
            assert len(pictures) == 1  # one access unit per message, none held back
            t_true, seq = timecode.read(pictures[0].to_ndarray(format="rgb24"))
            assert seq == f.seq == message.sequence and truth[seq] == t_true
            n += 1
    assert n == len(frames)
    from importers.frames import load_frames

    series = load_frames(files.paths[".xml"])["camera/color"]
    for i in (15, 3, 27, 28):  # decoded from the key frame before each, in any order
        assert timecode.read(series.frame_at(frames[i].t_ns)) == (truth[frames[i].seq], frames[i].seq)
    dev = open_device("camera", address=sim.address, format="mjpeg", size=SIZE, fps=30, encode="h264", gop=1000)
    try:
        dev.start()
        first = read_for(dev, 0.5)
        dev.run_starts(first[-1].t_ns + 100_000_000)  # a run starts in 0.1 s: its first frame is a key frame
        later = read_for(dev, 0.5)
    finally:
        dev.close()
    keys = [f.t_ns for f in first + later if f.key]
    assert len(keys) == 2 and keys[1] == min(f.t_ns for f in later if f.t_ns >= first[-1].t_ns + 100_000_000)


def _camera_process(simulate, truth_file, serial: str):
    """A simulated camera in a process of its own, writing its frames' true instants, and its address."""
    sp = simulate("camera", "--rate", "30", "--option", f"size={SIZE}", "--option", f"serial={serial}",
                  "--truth", str(truth_file))
    return sp, sp.wait_for(r"camera simulator on (tcp://\S+)").group(1)


@pytest.mark.parametrize("second", ["z16", "mjpeg"])
def test_two_cameras_of_one_client_are_paired_by_time(second, simulate, tmp_path, capsys, busy):
    """An RGB-D camera's colour and depth nodes, or a stereo pair: one recording, frames paired
    by their stamps, and the pairing error they report is the true one (from the truths).

    Each camera is a process of its own, as real cameras are: in the test's process its frames
    would wait for the interpreter behind the reader and the other camera (milliseconds under
    load), a delay no device has."""
    from acq_console.main import main
    from formats.camera import CameraHeader
    from formats.camera.files import CameraFiles
    from formats.camera.pairing import pair

    truth_files = [tmp_path / "a.csv", tmp_path / "b.csv"]
    cams = [_camera_process(simulate, f, s) for f, s in zip(truth_files, ["SIMCAM-0001", "SIMCAM-0002"])]
    dev = open_device("camera", address=",".join(a for _, a in cams), format=f"mjpeg,{second}", size=SIZE, fps=30)
    try:
        dev.start()
        frames = read_for(dev, 4.0)
    finally:
        dev.close()
    assert all(sp.interrupt() == 0 for sp, _ in cams)  # their truth files complete
    truth = [dict(map(tuple, read_truth(str(f)).tolist())) for f in truth_files]
    names = ["camera/color", "camera/depth"] if second == "z16" else ["camera/left", "camera/right"]
    assert dev.streams == names and dev.info["serial"] == "SIMCAM-0001 + SIMCAM-0002"
    by = {n: [f for f in frames if f.stream == n] for n in names}
    t = [np.array([f.t_ns for f in by[n]]) for n in names]
    ia, ib, diff = pair(t[0], t[1], int(1e9 / 30))
    assert len(ia) >= 90
    true_diff = np.array([truth[1][by[names[1]][j].seq] - truth[0][by[names[0]][i].seq] for i, j in zip(ia, ib)])
    err = np.abs(diff - true_diff)
    assert err.max() < 1_000_000, np.percentile(err, [50, 99, 100])  # the pairing error is measured, not guessed
    header = CameraHeader(device="camera", streams=dev.streams, sensors=dev.sensors, device_info=dev.info)
    with CameraFiles(tmp_path / "cam", header) as files:
        for f in frames:
            files.write(f)
    assert main(["inspect", files.paths[".xml"]]) == 0
    out = capsys.readouterr().out
    p50 = np.percentile(np.abs(diff) / 1e6, 50)
    assert re.search(rf"pairing    {names[0]} ~ {names[1]}: {len(ia)} pairs, \d+ unpaired, error {p50:.3f} /", out), out


def test_convert_to_mp4_keeps_every_frame_and_its_instant(sim, tmp_path, capsys):
    import av

    from acq_console.main import main
    from formats.camera import CameraHeader
    from formats.camera.files import CameraFiles

    dev = open_device("camera", address=sim.address, format="mjpeg", size=SIZE, fps=30)
    try:
        dev.start()
        frames = read_for(dev, 1.5)
    finally:
        dev.close()
    frames = frames[:10] + frames[13:]  # a gap in the recording: the video keeps it
    header = CameraHeader(device="camera", streams=dev.streams, sensors=dev.sensors, device_info=dev.info)
    with CameraFiles(tmp_path / "cam", header) as files:
        for f in frames:
            files.write(f)
    out = tmp_path / "cam.mp4"
    assert main(["convert", files.paths[".mcap"], str(out)]) == 0
    assert f"{len(frames)} frames of camera/color" in capsys.readouterr().out
    rows = read_sidecar(str(out) + ".t_ns.csv")
    assert [(q, t) for q, t in rows] == [(f.seq, f.t_ns) for f in frames]
    with av.open(str(out)) as container:
        decoded = list(container.decode(video=0))
    assert len(decoded) == len(frames)
    t0 = frames[0].t_ns
    for picture, f in zip(decoded, frames):
        assert timecode.read(picture.to_ndarray(format="rgb24"))[1] == f.seq
        assert abs(t0 + picture.pts * 1e9 / 90_000 - f.t_ns) < 20_000  # its instant, to the MPEG clock's tick
    assert main(["convert", files.paths[".mcap"], str(out)]) == 1  # never overwritten without --force
    assert "exists" in capsys.readouterr().err


def read_sidecar(path: str) -> list[tuple[int, int]]:
    with open(path, encoding="ascii") as f:
        assert f.readline() == "frame,seq,t_ns\n"
        return [tuple(int(x) for x in line.split(",")[1:]) for line in f]


def timecode_errors_ns(mcap_path: str) -> np.ndarray:
    """Each recorded frame's ``t_ns`` minus the true instant burned into it (its seq checked too)."""
    err = []
    with FramesMcapReader(mcap_path) as r:
        for f in r.frames():
            t_true, seq = decoded(f)
            assert seq == f.seq, (mcap_path, f.seq, seq)
            err.append(f.t_ns - t_true)
    return np.array(err, np.int64)


def test_the_local_lab_hosts_a_simulated_camera_in_a_process_of_its_own(tmp_path):
    from replay.lab import LocalLab

    with LocalLab(str(tmp_path), ids={"cam": "camera"}, sim_options={"cam": {"size": SIZE}}) as lab:
        assert lab.clients["cam"].simulator is not None  # hosted by its transport, as a serial simulator is
        stopped = lab.record(2.0, name="lab-camera")["stop"]["clients"]["cam"]
        lab.collect()
        session = lab.session_dir
    assert stopped["closed"] == "clean" and stopped["coverage"]["verdict"] == "complete", stopped
    assert stopped["counts"]["camera/color"]["count"] >= 55
    mcap = os.path.join(session, "run-001", "cam.mcap")
    assert validate(mcap) == [] and validate(mcap[:-5] + ".xml") == []
    err = np.abs(timecode_errors_ns(mcap))
    assert len(err) == stopped["counts"]["camera/color"]["count"]
    assert np.percentile(err, 99) < 1_000_000, np.percentile(err, [50, 99, 100])


class HalvingRelay:
    """A TCP relay in front of a simulated camera that hands the client each chunk the camera
    sent in two halves, a few milliseconds apart: a read wakes on the first half and comes back
    early with no whole frame, as a real link's reads of large frames do."""

    def __init__(self, target: str) -> None:
        host, port = target.removeprefix("tcp://").rsplit(":", 1)
        self.target = (host, int(port))
        self.server = socket.create_server(("127.0.0.1", 0))
        self.address = f"tcp://127.0.0.1:{self.server.getsockname()[1]}"
        self.socks: list[socket.socket] = [self.server]
        threading.Thread(target=self._accept, daemon=True).start()

    def _accept(self) -> None:
        while True:
            try:
                conn, _ = self.server.accept()
                peer = socket.create_connection(self.target)
            except OSError:
                return
            self.socks += [conn, peer]
            threading.Thread(target=self._pump, args=(conn, peer, False), daemon=True).start()
            threading.Thread(target=self._pump, args=(peer, conn, True), daemon=True).start()

    @staticmethod
    def _pump(src: socket.socket, dst: socket.socket, halve: bool) -> None:
        try:
            while data := src.recv(1 << 20):
                if halve and len(data) > 1:
                    dst.sendall(data[: len(data) // 2])
                    time.sleep(0.003)
                    data = data[len(data) // 2 :]
                dst.sendall(data)
        except OSError:
            pass

    def close(self) -> None:
        for s in self.socks:
            s.close()


def test_a_read_back_early_without_a_whole_frame_keeps_the_warm_up(sim):
    """Frames are held until the camera clock's fit spans a second; a read of two cameras that
    came back early because only part of a frame had arrived is no pause of the cameras, and
    must not end the warm-up (it did: the first frames kept the stamps of a fit a few reads old,
    a millisecond off under load)."""
    other = open_simulator("camera", rate_hz=30, size=SIZE).start()
    relays = [HalvingRelay(sim.address), HalvingRelay(other.address)]
    dev = open_device("camera", address=",".join(r.address for r in relays), format="mjpeg,z16", size=SIZE, fps=30)
    early_empty = 0
    try:
        dev.start()
        end = time.monotonic() + 0.6
        while time.monotonic() < end:
            began = time.monotonic()
            got = dev.read(0.1)
            early_empty += not got and time.monotonic() - began < 0.1
            assert got == [], f"{len(got)} frames released before the clock's fit spans a second"
        assert dev.holding()  # what came is still held
    finally:
        dev.close()
        for r in relays:
            r.close()
        other.stop()
    assert early_empty > 0  # the relay made reads come back early with no whole frame
