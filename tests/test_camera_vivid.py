"""The camera driver on real V4L2 capture devices: the kernel's ``vivid`` test driver.

This machine's kernel has no V4L2 devices, so these tests run inside the test virtual
machine beside the SocketCAN ones (``python -m tests.vm_can`` loads ``vivid n_devs=2
node_types=0x1,0x1``: two capture nodes, /dev/video0 and /dev/video1, of two instances).
The guest is slow: few tests, small pictures, a low rate.
"""

from __future__ import annotations

import io
import os
import subprocess
import time
from pathlib import Path

import numpy as np
import pytest
from PIL import Image

from acq_clients.devices import DeviceState, open_device
from acq_common.errors import DeviceOptionError
from formats.camera import CameraHeader
from formats.camera.files import CameraFiles, validate

NODE, OTHER = "/dev/video0", "/dev/video1"
SIZE, FPS = "320x180", 10.0  # a size and rate of vivid's webcam input
LINK = "/dev/handle-vivid-camera"  # a name the test points at one node or the other (guest only)
VIVID = ["modprobe", "vivid", "n_devs=2", "node_types=0x1,0x1"]
pytestmark = [
    pytest.mark.vivid,
    pytest.mark.timeout(900),
    pytest.mark.skipif(not Path(NODE).exists(),
                       reason=f"no V4L2 device {NODE} here: run `python -m tests.vm_can` (boots a VM with vivid)"),
]


def read_until(dev, n: int, timeout: float = 60.0) -> list:
    out, end = [], time.monotonic() + timeout
    while len(out) < n and time.monotonic() < end:
        out += dev.read(0.2)
    return out


def camera(address: str = NODE, fmt: str = "yuyv"):
    return open_device("camera", address=address, format=fmt, size=SIZE, fps=FPS)


def test_formats_identity_and_files(tmp_path):
    dev = camera()
    try:
        assert dev.info["driver"] == "vivid" and dev.info["bus"].startswith("platform:vivid-000"), dev.info
        dev.start()
        frames = read_until(dev, 15) + dev.release_held()
    finally:
        dev.close()
    assert len(frames) >= 15
    seq = np.array([f.seq for f in frames])
    t = np.array([f.t_ns for f in frames])
    assert (np.diff(seq) >= 1).all() and (np.diff(t) > 0).all()
    # the kernel stamped each frame before the driver read it, at about the configured period
    assert all(f.t_ns <= f.t_read_ns for f in frames)
    assert abs(np.median(np.diff(t) / np.diff(seq)) - 1e9 / FPS) < 0.05e9 / FPS
    img = np.asarray(Image.open(io.BytesIO(frames[-1].data)))
    assert img.shape == (180, 320, 3) and frames[-1].encoding == "jpeg"
    header = CameraHeader(device="camera", streams=dev.streams, sensors=dev.sensors, device_info=dev.info)
    with CameraFiles(tmp_path / "cam", header) as files:
        for f in frames:
            files.write(f)
    assert validate(files.paths[".xml"]) == [] and validate(files.paths[".mcap"]) == []
    with pytest.raises(DeviceOptionError, match=r"gives 320x180 \w+, not 320x180 mjpeg"):
        camera(fmt="mjpeg")  # vivid's webcam has no MJPEG: refused, saying what it gives


def test_a_stalled_reader_loses_frames_counted_from_sequence_numbers():
    dev = camera()
    try:
        dev.start()
        frames = read_until(dev, 3)
        time.sleep(1.5)  # the client stalls: the camera fills its 4 buffers, then drops frames
        frames += read_until(dev, 8)
    finally:
        dev.close()
    seq = np.array([f.seq for f in frames])
    missing = int((np.diff(seq) - 1).sum())
    assert missing > 0 and dev.stats.dropped == missing


def _press_disconnect(node: str) -> None:
    from linuxpy.video.device import Device

    with Device(node) as d:
        button = next(c for c in d.controls.values() if getattr(c, "config_name", "") == "disconnect")
        button.push()


def _reload_vivid(timeout: float = 60.0) -> None:
    end = time.monotonic() + timeout
    while subprocess.run(["rmmod", "vivid"], capture_output=True).returncode != 0:  # in use for a moment
        assert time.monotonic() < end, "vivid stays in use"
        time.sleep(0.2)
    subprocess.run(VIVID, check=True)


def test_unplug_reconnect_and_another_camera_refused():
    os.symlink(NODE, LINK)
    dev = camera(LINK)
    try:
        dev.start()
        assert read_until(dev, 3)
        _press_disconnect(NODE)  # vivid's own hot-unplug
        end = time.monotonic() + 60
        while dev.state != DeviceState.LOST and time.monotonic() < end:
            dev.read(0.2)
        assert dev.state == DeviceState.LOST
        os.remove(LINK)
        os.symlink(OTHER, LINK)  # another camera where this one was
        while not any(e["kind"] == "device_refused" for e in dev.events) and time.monotonic() < end:
            assert not dev.read(0.2)
        refused = [e for e in dev.events if e["kind"] == "device_refused"]
        assert refused and refused[0]["detail"]["found"]["bus"].startswith("platform:vivid-001"), dev.events
        os.remove(LINK)
        _reload_vivid()  # the unplugged camera comes back
        os.symlink(NODE, LINK)
        frames = []
        while not frames and time.monotonic() < end + 60:
            frames = dev.read(0.2)
        assert frames and dev.state == DeviceState.STREAMING and dev.stats.reconnects == 1
        kinds = [e["kind"] for e in dev.pop_events()]
        assert kinds[0] == "device_lost" and kinds[-1] == "device_reconnected"
    finally:
        dev.close()
        if os.path.lexists(LINK):
            os.remove(LINK)
