"""Cameras in the live views: a Foxglove client receives each camera's live thumbnails as
``foxglove.CompressedImage`` and they decode, at the cameras' live rate beside a glove's samples
(counted over device time, the machine loaded); the browser console shows a thumbnail per camera
that follows the run.

Two camera clients (``handle client camera``) read simulated cameras in this process: one at
320 x 240, whose frames fit a thumbnail and go out as the camera gave them (the timecode burned
into each picture says which frame it is), one at 640 x 480, shrunk to 320 x 240.
"""

from __future__ import annotations

import asyncio
import io
import json
import struct
import time
from collections import defaultdict

import numpy as np
import pytest
from PIL import Image

from acq_console.live import image_topic, json_topic
from acq_synthetic import timecode
from formats.camera.thumbnail import LIVE_FRAME_HZ, LIVE_PERIOD_NS, THUMB_SIZE
from replay.simulators import open_simulator
from tests.support.zenoh_router import Proc, free_port, handle, lab, procs  # noqa: F401 (fixtures)
from tests.test_console import browser  # noqa: F401 (fixture)
from tests.test_coordinator import _wait_state

pytestmark = pytest.mark.slow

websockets = pytest.importorskip("websockets", reason="the Foxglove tests need the 'websockets' package (test extras)")
from tests.test_live import Decoder  # noqa: E402

CAMERAS = {"cam": "320x240", "cam2": "640x480"}  # client id -> the camera's picture size
GLOVE = "glove"
LIVE_HZ = 30.0  # the clients' live rate (handle client --live-hz default)
RATE_SHARE = 0.9  # of its live rate, counted over a stream's device time, that must reach the viewer
WATCH_S = 8.0


@pytest.fixture
def camera_lab(lab, tmp_path):  # noqa: F811 (fixture)
    """A coordinator, a glove client and the two camera clients, all idle."""
    lab.start_server()
    lab.start_client(GLOVE)
    for cid, size in CAMERAS.items():  # the lab stops its simulators and clients at the end
        sim = lab.sims[cid] = open_simulator("camera", keep_truth=True, rate_hz=30, size=size).start()
        lab.clients[cid] = lab.start(
            ["client", "camera", "--id", cid, "--connect", lab.endpoint, "--data", lab.client_dir(cid),
             "--device", sim.address, "--format", "mjpeg", "--size", size, "--fps", "30"],
            str(tmp_path / f"{cid}.log"))
    for cid in (GLOVE, *CAMERAS):
        lab.clients[cid].wait_log("connected, device")
        _wait_state(lab, cid, "idle")
    return lab


async def _collect(port: int, seconds: float) -> tuple[dict[str, dict], dict[str, list]]:
    """Subscribe to every channel as it is advertised, for ``seconds``; decoded messages by topic."""
    channels: dict[int, dict] = {}
    decoders: dict[int, Decoder] = {}
    decoded: dict[str, list] = defaultdict(list)
    async with websockets.connect(f"ws://127.0.0.1:{port}", subprotocols=["foxglove.sdk.v1"], max_size=None) as ws:
        end = time.monotonic() + seconds
        while (left := end - time.monotonic()) > 0:
            try:
                msg = await asyncio.wait_for(ws.recv(), timeout=left)
            except asyncio.TimeoutError:
                break
            if isinstance(msg, str):
                doc = json.loads(msg)
                if doc["op"] == "advertise":
                    for ch in doc["channels"]:
                        channels[ch["id"]], decoders[ch["id"]] = ch, Decoder(ch)
                    await ws.send(json.dumps({"op": "subscribe", "subscriptions": [
                        {"id": ch["id"], "channelId": ch["id"]} for ch in doc["channels"]]}))
                continue
            sub, log_time = struct.unpack_from("<IQ", msg, 1)
            decoded[channels[sub]["topic"]].append((log_time, decoders[sub].decode(msg[13:])))
    return {ch["topic"]: ch for ch in channels.values()}, decoded


def _rate(stamps_ns: list[int]) -> float:
    """Samples a second over the stream's own (device) time."""
    t = np.array(stamps_ns, np.int64)
    return (len(t) - 1) / ((t[-1] - t[0]) / 1e9)


def _start_run(lab) -> None:  # noqa: F811 (fixture name)
    code, out, err = handle("run", "start", "--connect", lab.endpoint, "--at", "+0.5s")
    assert code == 0, out + err


def test_foxglove_receives_each_cameras_frames_at_their_live_rate(camera_lab, tmp_path, busy):
    lab = camera_lab
    port = free_port()
    live = lab.start(["live", "--connect", lab.endpoint, "--foxglove", f"127.0.0.1:{port}"], str(tmp_path / "live.log"))
    live.wait_log("live view for Foxglove on", timeout=30)
    _start_run(lab)
    for cid in (GLOVE, *CAMERAS):
        _wait_state(lab, cid, "recording")
    advertised, decoded = asyncio.run(_collect(port, WATCH_S))
    _, out, err = handle("run", "stop", "--connect", lab.endpoint, "--at", "+0.3s")
    # every file closed clean with the viewer attached (a frame the simulator, in this loaded
    # process, rendered too late for its slot is the simulated camera's drop, not the live view's)
    assert out.count("closed clean") == 1 + len(CAMERAS), out + err

    for cid, size in CAMERAS.items():
        topic = image_topic(cid, "camera/color")
        assert topic in advertised, f"{topic} never advertised (have {sorted(advertised)})"
        assert advertised[topic]["schemaName"] == "foxglove.CompressedImage"
        assert json_topic(cid, "camera/color") not in advertised  # pictures only, no values
        msgs = decoded[topic]
        stamps = [lt for lt, _ in msgs]
        assert stamps == [m.timestamp.seconds * 1_000_000_000 + m.timestamp.nanos for _, m in msgs]
        assert len(msgs) >= 10, f"{topic}: {len(msgs)} pictures in {WATCH_S} s"
        # one picture per live slot of device time: the camera's live rate, none short
        assert _rate(stamps) >= RATE_SHARE * LIVE_FRAME_HZ, (topic, _rate(stamps))
        assert min(np.diff(stamps)) > LIVE_PERIOD_NS // 2, topic
        for _, m in msgs:
            assert m.format == "jpeg" and m.frame_id == f"{cid}/camera/color"
            img = Image.open(io.BytesIO(m.data))
            assert img.format == "JPEG"
            w, h = (int(v) for v in size.split("x"))
            scale = min(1.0, THUMB_SIZE[0] / w, THUMB_SIZE[1] / h)
            assert img.size == (round(w * scale), round(h * scale)), (topic, img.size)
            img.load()
    # a thumbnail that is the camera's own frame shows the instant it is stamped with
    truth = dict(lab.sims["cam"].truth)
    for _, m in decoded[image_topic("cam", "camera/color")]:
        t_true, seq = timecode.read(np.asarray(Image.open(io.BytesIO(m.data))))
        assert truth[seq] == t_true
        t_ns = m.timestamp.seconds * 1_000_000_000 + m.timestamp.nanos
        assert abs(t_ns - t_true) < 5_000_000, (seq, t_ns - t_true)
    # the glove beside them at its live rate
    glove = [doc["t_ns"] for _, doc in decoded[json_topic(GLOVE, "cyberglove/joints")]]
    assert _rate(glove) >= RATE_SHARE * LIVE_HZ, _rate(glove)


def test_console_shows_a_thumbnail_per_camera_that_follows_the_run(camera_lab, tmp_path, browser):  # noqa: F811
    from playwright.sync_api import expect

    lab = camera_lab
    port = free_port()
    con = lab.start(["console", "--connect", lab.endpoint, "--http", f"127.0.0.1:{port}"], str(tmp_path / "con.log"))
    con.wait_log("operator console on", timeout=30)
    page = browser.new_page(viewport={"width": 1500, "height": 900})
    errors: list[str] = []
    page.on("pageerror", lambda e: errors.append(str(e)))
    page.goto(f"http://127.0.0.1:{port}/")
    expect(page.locator("#clients tbody tr")).to_have_count(1 + len(CAMERAS), timeout=20_000)
    _start_run(lab)
    seen: dict[str, list[int]] = {}
    for cid, size in CAMERAS.items():
        sel = f'#clients tr[data-client="{cid}"] img.thumb'
        expect(page.locator(sel)).to_have_count(1, timeout=15_000)
        page.wait_for_function("sel => { const i = document.querySelector(sel); return i && i.complete && "
                               "i.naturalWidth > 0 && Number(i.dataset.samples || 0) >= 3; }", arg=sel, timeout=20_000)
        first = int(page.locator(sel).get_attribute("data-t"))
        page.wait_for_function("([sel, t]) => Number(document.querySelector(sel).dataset.t) > t",
                               arg=[sel, first], timeout=10_000)
        w, h = (int(v) for v in size.split("x"))
        scale = min(1.0, THUMB_SIZE[0] / w, THUMB_SIZE[1] / h)
        assert page.locator(sel).evaluate("i => [i.naturalWidth, i.naturalHeight]") == [round(w * scale),
                                                                                       round(h * scale)]
        seen[cid] = [first, int(page.locator(sel).get_attribute("data-t"))]
    # the glove's row still plots, no picture in it
    assert page.locator(f'#clients tr[data-client="{GLOVE}"] img').count() == 0
    assert page.locator(f'#clients tr[data-client="{GLOVE}"] canvas').count() >= 1
    _, out, err = handle("run", "stop", "--connect", lab.endpoint, "--at", "+0.3s")
    assert out.count("closed clean") == 1 + len(CAMERAS), out + err
    assert not errors, errors
    for cid, (a, b) in seen.items():
        assert b > a, cid
