"""The annotation page (``handle annotate SESSION --http``) in a real browser (Playwright driving Debian's
chromium) on a demo session with two camera views (``handle demo``'s cameras, and a run without
cameras added to the session: tests/support/camera_session.py).

The frame a view shows is read from the pixels the browser drew (a screenshot of the image
element), from the timecode the simulated camera burned into it, never from what the page
says; the frame it must show is found from the recorded frames' instants and the frame
numbers burned into the recorded pictures. ``HANDLE_ANNOTATE_SCREENSHOT=docs/annotate.png``
keeps the page's screenshot.
"""

from __future__ import annotations

import io
import json
import os
import shutil
import sys
import urllib.error
import urllib.request
import xml.etree.ElementTree as ET

import numpy as np
import pytest

from acq_synthetic import timecode
from importers import load_session
from importers.agreement import session_agreement
from importers.align import fit_clock
from tests.support.camera_session import CAMERAS, GLOVE, NOTE, record_camera_session
from tests.support.zenoh_router import Proc, free_port, handle
from tests.test_console import browser  # noqa: F401  (the browser fixture)

pytestmark = pytest.mark.slow


@pytest.fixture(scope="module")
def session_dir(tmp_path_factory) -> str:
    return record_camera_session(tmp_path_factory.mktemp("annotate-session"))


@pytest.fixture(scope="module")
def page_url(session_dir, tmp_path_factory):
    port = free_port()
    p = Proc(["annotate", session_dir, "--http", f"127.0.0.1:{port}"],
             str(tmp_path_factory.mktemp("annotate") / "annotate.log"))
    try:
        p.wait_log("annotation page on", timeout=30)
        yield f"http://127.0.0.1:{port}/"
    finally:
        p.close()


def _truth(session_dir: str, run: int = 1):
    """Run start, and per camera its frames' instants (ns from the run's start, coordinator clock, as the
    importers read them from the files) and the frame number the camera burned into each recorded picture."""
    run_ = load_session(session_dir).runs[run]
    t0 = run_.info.start_ns
    out = {}
    for cid in CAMERAS:
        series = run_.frames(cid)["camera/color"]
        burned = np.array([timecode.read(series.picture(i))[1] for i in range(len(series))])
        out[cid] = (fit_clock(series.clock).to_coordinator(series.t_ns) - t0, burned)
    return t0, out


def _open(browser, url, run: int = 1):  # noqa: F811
    page = browser.new_page(viewport={"width": 1400, "height": 1000})
    errors: list[str] = []
    page.on("pageerror", lambda e: errors.append(str(e)))
    page.goto(url if run == 1 else f"{url}?run={run}")
    page.wait_for_function(f"document.body.dataset.run === '{run}'", timeout=20_000)
    return page, errors


def _settled(page) -> None:
    """Wait until every view's image has loaded what was last asked of it."""
    page.wait_for_function("[...document.querySelectorAll('#views img')].every(i => i.complete && "
                           "i.dataset.loading !== undefined && i.dataset.index === i.dataset.loading)")


def _drawn_seq(page, view: int) -> int:
    """The frame number burned into the picture the browser drew for a view."""
    from PIL import Image

    png = page.locator(f'figure[data-view="{view}"] img').screenshot()
    return timecode.read(np.asarray(Image.open(io.BytesIO(png)).convert("RGB")))[1]


def _go(page, t_ns: int) -> None:
    page.get_by_label("Time", exact=True).fill(f"{t_ns // 10**9}.{t_ns % 10**9:09d}")
    page.get_by_role("button", name="Go").click()
    _settled(page)


def _expected(truth, t_ns: int) -> list[int]:
    return [int(seq[np.searchsorted(t, t_ns, side="right") - 1]) for t, seq in (truth[c] for c in CAMERAS)]


def test_each_view_shows_the_last_frame_at_or_before_the_sought_time(session_dir, page_url, browser):  # noqa: F811
    _, truth = _truth(session_dir)
    page, errors = _open(browser, page_url)
    assert page.locator("#views img").count() == 2
    left_t = truth[CAMERAS[0]][0]
    sought = []
    for k in (5, 30, 61, len(left_t) - 3):
        sought += [int(left_t[k]), int(left_t[k]) - 1, (int(left_t[k]) + int(left_t[k + 1])) // 2]
    right_t = truth[CAMERAS[1]][0]
    sought += [int(right_t[40]), int(right_t[40]) - 1]
    for t in sought:
        _go(page, t)
        assert [_drawn_seq(page, v) for v in (0, 1)] == _expected(truth, t), t
    # a frame on with the button, then with the key: the next frame of either view
    ticks = np.unique(np.concatenate([truth[c][0] for c in CAMERAS]))
    _go(page, int(left_t[20]))
    j = int(np.searchsorted(ticks, left_t[20]))
    for n, press in enumerate((lambda: page.get_by_role("button", name="|▶").click(),
                               lambda: page.keyboard.press("ArrowRight")), 1):
        page.locator("#timeline").focus()
        press()
        _settled(page)
        assert [_drawn_seq(page, v) for v in (0, 1)] == _expected(truth, int(ticks[j + n]))
    # playing at half speed, then paused: both views show the frames of the paused instant
    page.get_by_label("Speed", exact=True).select_option("0.5")
    page.get_by_role("button", name="Play").click()
    page.wait_for_function("window.annotate.state.t > %d" % (int(left_t[20]) + 300_000_000))
    page.get_by_role("button", name="Pause").click()
    _settled(page)
    paused = page.evaluate("window.annotate.state.t")
    assert [_drawn_seq(page, v) for v in (0, 1)] == _expected(truth, paused)
    assert not errors, errors


def test_labels_made_with_the_keyboard_are_stored_exported_and_compared(session_dir, page_url, browser, tmp_path):  # noqa: F811
    """Each label starts and ends at an instant the first camera took a frame: the annotator sees that
    frame (not the one before) when pressing the key, and the label holds that very instant."""
    from playwright.sync_api import expect
    from pynwb import NWBHDF5IO

    t0, truth = _truth(session_dir)
    left_t = truth[CAMERAS[0]][0]
    page, errors = _open(browser, page_url)

    def frame_near(seconds: float) -> int:  # the first frame instant of the first camera at or after
        return int(left_t[np.searchsorted(left_t, seconds * 1e9)])

    def press_at(t_ns: int, key: str) -> None:
        _go(page, t_ns)
        assert [_drawn_seq(page, v) for v in (0, 1)] == _expected(truth, t_ns), t_ns
        page.locator("#timeline").focus()
        page.keyboard.press(key)

    def label(annotator: str, key: str, start: int, end: int | None = None) -> None:
        rows = page.locator("#labels tbody tr").count()
        page.get_by_label("Annotator", exact=True).fill(annotator)
        press_at(start, key)
        if end is not None:
            press_at(end, key)
        expect(page.locator("#labels tbody tr")).to_have_count(rows + 1, timeout=10_000)
        expect(page.locator("#message")).to_contain_text(f"by {annotator}")

    def secs(t_ns: int) -> str:  # seconds as the exports write them
        return f"{t_ns / 1e9:.6f}"

    a, b, slip = frame_near(1.0), frame_near(2.0), frame_near(2.5)
    label("alice", "3", a, b)
    label("alice", "s", slip)
    expect(page.locator("#labels tbody tr")).to_have_count(2)
    labels = load_session(session_dir).runs[1].labels
    assert [(x.by, x.label, x.start_ns - t0, x.end_ns - t0, x.tool) for x in labels] == [
        ("alice", "Primitive_3", a, b, "handle annotate"), ("alice", "slip", slip, slip, "handle annotate")]
    code, text, err = handle("annotate", "export", session_dir)
    assert code == 0, err
    rows = [ln.split("\t") for ln in text.splitlines()[2:]]
    assert [r[:6] for r in rows] == [["1", "alice", "Primitive_3", "interval", secs(a), secs(b)],
                                     ["1", "alice", "slip", "instant", secs(slip), secs(slip)]]
    code, xml, err = handle("annotate", "export", session_dir, "--format", "xml")
    assert code == 0, err
    got = [(e.get("annotator"), e.get("name"), e.get("start_s"), e.get("end_s")) for e in ET.fromstring(xml).iter("label")]
    assert got == [("alice", "Primitive_3", secs(a), secs(b)), ("alice", "slip", secs(slip), secs(slip))]
    code, out, err = handle("session", "export", session_dir, "--nwb", str(tmp_path / "s.nwb"))
    assert code == 0, out + err
    assert ("camera recordings are not part of the NWB export (their frames stay in the session folder): "
            + ", ".join(f"run-001/{c}" for c in CAMERAS)) in err
    with NWBHDF5IO(str(tmp_path / "s.nwb"), "r") as nwb:
        table = nwb.read().intervals["labels"].to_dataframe()
        assert list(zip(table["by"], table["label"])) == [("alice", "Primitive_3"), ("alice", "slip")]
        assert list(table["stop_time"] - table["start_time"]) == pytest.approx([(b - a) / 1e9, 0.0])

    # a second annotator, on their own; the agreement table compares them on the first camera's frames
    label("bob", "3", frame_near(1.5), b)
    label("bob", "1", b, slip)
    expect(page.locator("#labels tbody tr")).to_have_count(4)
    [row] = session_agreement(session_dir, run=1, frames_of=CAMERAS[0])
    assert (row.a, row.b) == ("alice", "bob") and row.overlap["Primitive_3"] == pytest.approx(0.5, abs=0.02)
    cells = page.locator("#agreement tbody tr").first.locator("td")
    expect(cells.nth(0)).to_have_text("alice / bob", timeout=10_000)
    expect(cells.nth(3)).to_have_text(f"{row.kappa:.3f}")
    expect(cells.nth(5)).to_contain_text(f"Primitive_3 {row.overlap['Primitive_3']:.2f}")
    code, out, _ = handle("annotate", "agreement", session_dir, "--frames-of", CAMERAS[0])
    assert code == 0 and "alice / bob" in out and f"{row.kappa:.3f}" in out
    if os.environ.get("HANDLE_ANNOTATE_SCREENSHOT"):
        _go(page, int(1.8e9))
        page.screenshot(path=os.environ["HANDLE_ANNOTATE_SCREENSHOT"], full_page=True)
    # a key pressed without an annotator's name stores nothing and says why
    page.get_by_label("Annotator", exact=True).fill("")
    page.locator("#timeline").focus()
    page.keyboard.press("s")
    expect(page.locator("#message")).to_contain_text("who labels?")
    assert len(load_session(session_dir).runs[1].labels) == 4
    assert not errors, errors


def test_a_run_without_cameras_still_shows_its_signals_and_notes(session_dir, page_url, browser):  # noqa: F811
    """Run 2 was recorded without cameras (the glove alone, with a note, on the demo's session), so the page
    is asked for a run whose manifest and folder have no camera, not one whose camera files went missing.
    Picked on the page after run 1 its views go; picked back, run 1's views show the right frames again."""
    from playwright.sync_api import expect

    page, first_errors = _open(browser, page_url, run=2)
    expect(page.locator("#no-views")).to_be_visible()
    assert page.locator("#views img").count() == 0
    page, errors = _open(browser, page_url)  # picked on the page, after a run with cameras
    assert page.locator("#views img").count() == 2
    page.get_by_label("Run", exact=True).select_option("2")
    page.wait_for_function("document.body.dataset.run === '2'")
    expect(page.locator("#no-views")).to_be_visible()
    assert page.locator("#views img").count() == 0
    assert page.evaluate("window.annotate.state.run.notes.map(n => n.text)") == [NOTE]
    doc = json.loads(urllib.request.urlopen(page_url + "api/run/2", timeout=10).read())
    assert doc["views"] == [] and [s["stream"] for s in doc["signals"]] == [f"{GLOVE}/joints"]
    assert [n["text"] for n in doc["notes"]] == [NOTE] and 0 < doc["notes"][0]["t"]
    page.get_by_role("button", name="|▶").click()  # a step without frames moves the time
    page.wait_for_function("window.annotate.state.t > 0")
    # back to run 1: its views again, showing the frames of a sought frame instant
    page.get_by_label("Run", exact=True).select_option("1")
    page.wait_for_function("document.body.dataset.run === '1'")
    expect(page.locator("#no-views")).to_be_hidden()
    _, truth = _truth(session_dir)
    at = int(truth[CAMERAS[1]][0][50])
    _go(page, at)
    assert [_drawn_seq(page, v) for v in (0, 1)] == _expected(truth, at)
    assert not first_errors and not errors, (first_errors, errors)


def test_frames_by_instant_over_http_and_clear_refusals(session_dir, page_url):
    _, truth = _truth(session_dir)
    t, seq = truth[CAMERAS[1]]
    for at in (int(t[10]), int(t[10]) - 1):
        with urllib.request.urlopen(f"{page_url}api/run/1/frame?view=1&t={at}", timeout=10) as r:
            assert r.headers["Content-Type"] == "image/jpeg"
            assert int(r.headers["X-Frame-Seq"]) == _expected(truth, at)[1]
            from PIL import Image

            assert timecode.read(np.asarray(Image.open(io.BytesIO(r.read()))))[1] == _expected(truth, at)[1]
    for path, status, words in [("api/run/9", 404, "has no run 9"), ("api/run/1/frame?view=5&i=0", 404, "no camera view 5"),
                                ("api/run/1/frame?view=0&i=99999", 404, "has no frame 99999"),
                                ("api/run/1/frame?view=0", 400, "give t= as an integer")]:
        try:
            urllib.request.urlopen(page_url + path, timeout=10)
            raise AssertionError(f"{path} was answered")
        except urllib.error.HTTPError as exc:
            assert exc.code == status and words in json.loads(exc.read())["error"], path
    body = json.dumps({"key": "3", "start": 0, "end": 10**9, "annotator": "eve"}).encode()
    req = urllib.request.Request(page_url + "api/run/1/labels", data=body, method="POST",
                                 headers={"Content-Type": "application/json", "Origin": "http://elsewhere.example"})
    try:
        urllib.request.urlopen(req, timeout=10)
        raise AssertionError("a label from another origin was taken")
    except urllib.error.HTTPError as exc:
        assert exc.code == 403 and "only from this annotation page" in json.loads(exc.read())["error"]


def test_an_unknown_session_is_refused_clearly(tmp_path):
    code, out, err = handle("annotate", str(tmp_path / "nope"), "--http", "127.0.0.1:0")
    assert code == 1 and "no such session folder" in err
    (tmp_path / "empty").mkdir()
    code, out, err = handle("annotate", "serve", str(tmp_path / "empty"))
    assert code == 1 and "not a session folder" in err
    shutil.rmtree(tmp_path / "empty")


def test_h264_views_are_decoded_from_their_key_frame_and_sent_as_png(tmp_path, monkeypatch):
    from PIL import Image

    from acq_clients.devices.h264 import H264Encoder
    from acq_console.annotate_data import AnnotationSession
    from acq_console.annotate_web import AnnotationServer
    from acq_synthetic.camera_world import CameraScene
    from formats.camera import CameraHeader, EncodedFrame
    from formats.camera.files import CameraFiles

    pytest.importorskip("av", reason="H.264 needs PyAV (the 'video' extra)")
    run = tmp_path / "s" / "run-001"
    run.mkdir(parents=True)
    t0, period, n = 1_800_000_000 * 10**9, 10**9 // 30, 30
    enc, scene = H264Encoder("mjpeg", 320, 240, 30, gop=10), CameraScene("grasp")
    header = CameraHeader(device="camera", streams=["camera/color"],
                          sensors={"camera/color": {"encoding": "h264", "width": 320, "height": 240, "fps": 30}})
    with CameraFiles(run / "cam", header) as files:
        for k in range(n):
            t = t0 + k * period
            buf = io.BytesIO()
            Image.fromarray(timecode.burn(scene.colour(t / 1e9, 320, 240), t, k)).save(buf, format="JPEG")
            [(data, key)] = enc.encode(buf.getvalue(), key=k == 0)
            files.write(EncodedFrame("camera/color", t, k, data, "h264", t, key))
    (tmp_path / "s" / "session.json").write_text(json.dumps({"format": "handle-session", "version": 1, "session": "s", "runs": [
        {"number": 1, "dir": "run-001", "state": "stopped", "scheduled_start_ns": t0, "scheduled_stop_ns": t0 + n * period}]}))
    with AnnotationServer(AnnotationSession(str(tmp_path / "s")), "127.0.0.1", 0) as server:
        url = f"http://127.0.0.1:{server.port}/api/run/1/frame?view=0"
        for k in (17, 3, 25, 26):  # out of order: each decoded from the key frame before it
            with urllib.request.urlopen(f"{url}&t={k * period + period // 2}", timeout=10) as r:
                assert r.headers["Content-Type"] == "image/png" and int(r.headers["X-Frame-Index"]) == k
                assert timecode.read(np.asarray(Image.open(io.BytesIO(r.read())).convert("RGB"))) == (t0 + k * period, k)
        doc = json.loads(urllib.request.urlopen(f"http://127.0.0.1:{server.port}/api/run/1", timeout=10).read())
        assert doc["views"][0]["encoding"] == "h264" and doc["views"][0]["refused"] == ""
        # no offset records in this file: its view keeps the client clock, and the page says so
        assert doc["problems"] == ["cam camera/color: client clock (no clock offset records to align with)"]
    # without PyAV the view is refused with what to install, and its frames are not served
    monkeypatch.setitem(sys.modules, "av", None)
    with AnnotationServer(AnnotationSession(str(tmp_path / "s")), "127.0.0.1", 0) as server:
        doc = json.loads(urllib.request.urlopen(f"http://127.0.0.1:{server.port}/api/run/1", timeout=10).read())
        assert "pip install 'handle-acq[video]'" in doc["views"][0]["refused"]
        with pytest.raises(urllib.error.HTTPError) as refused:
            urllib.request.urlopen(f"http://127.0.0.1:{server.port}/api/run/1/frame?view=0&i=3", timeout=10)
        assert refused.value.code == 400 and "PyAV" in json.loads(refused.value.read())["error"]
