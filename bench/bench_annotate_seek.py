"""Seek latency of the annotation page: from asking for an instant to both views' frames drawn.

    python -m bench.bench_annotate_seek [--seconds 60] [--size 640x480] [--fps 30] [--seeks 300] [--load 0]

Writes a session of one run of ``--seconds`` with two camera views (the simulated camera's
pictures with their burned-in timecode, JPEG, through the camera files' writers, the second
camera's frames half a period after the first's) and a synthetic CyberGlove, serves it with
``handle annotate SESSION --http`` (a process of its own) and opens the page in chromium
(Playwright, Debian's ``/usr/bin/chromium``). In the browser, ``performance.now()`` is taken
before the page is asked for an instant (``window.annotate.seek``) and after every view's
image has fired its ``load`` event and its ``decode()`` has resolved; printed: p50, p99 and
max over ``--seeks`` random instants (each frame fetched for the first time), and over as
many steps of one frame forward. ``--load N`` keeps N busy processes running meanwhile.
"""

from __future__ import annotations

import argparse
import io
import json
import os
import random
import shutil
import sys
import tempfile
import time

import numpy as np

from acq_synthetic import timecode
from acq_synthetic.camera_world import CameraScene
from acq_synthetic.recordings import synthesize
from formats.camera import CameraHeader, EncodedFrame
from formats.camera.files import CameraFiles
from replay.processes import BusyProcesses, Proc, free_port, wait_until

CHROMIUM = shutil.which("chromium") or "/usr/bin/chromium"


def write_camera(stem: str, t0: int, seconds: float, size: tuple[int, int], fps: float, phase: float) -> int:
    """One camera's run: frames at ``t0 + (k + phase) / fps``, JPEG, with their timecode."""
    from PIL import Image

    w, h = size
    header = CameraHeader(device="camera", streams=["camera/color"],
                          sensors={"camera/color": {"encoding": "jpeg", "width": w, "height": h, "fps": fps}})
    scene = CameraScene("grasp")
    n = int(seconds * fps)
    with CameraFiles(stem, header) as files:
        for k in range(n):
            t = t0 + int((k + phase) * 1e9 / fps)
            buf = io.BytesIO()
            Image.fromarray(timecode.burn(scene.colour(t / 1e9, w, h), t, k)).save(buf, format="JPEG", quality=80)
            files.write(EncodedFrame("camera/color", t, k, buf.getvalue(), "jpeg", t))
    return n


def write_session(folder: str, seconds: float, size: tuple[int, int], fps: float) -> int:
    """A session folder with run 1: two camera views and a glove; returns the frames per view."""
    run = os.path.join(folder, "run-001")
    os.makedirs(run)
    t0 = time.time_ns()
    n = 0
    for cid, phase in (("cam_left", 0.0), ("cam_right", 0.5)):
        n = write_camera(os.path.join(run, cid), t0, seconds, size, fps, phase)
    synthesize("cyberglove", os.path.join(run, "glove.mcap"), seconds=seconds, progress=False)
    manifest = {"format": "handle-session", "version": 1, "session": os.path.basename(folder),
                "runs": [{"number": 1, "dir": "run-001", "name": "bench", "state": "stopped",
                          "scheduled_start_ns": t0, "scheduled_stop_ns": t0 + int(seconds * 1e9)}]}
    with open(os.path.join(folder, "session.json"), "w") as f:
        json.dump(manifest, f)
    return n


MEASURE = """async (ts) => {
  const out = [];
  for (const t of ts) {
    const a = performance.now();
    await window.annotate.seek(t);
    out.push(performance.now() - a);
  }
  return out;
}"""


def measure(url: str, seeks: int, seconds: float, screenshot: str | None) -> dict[str, list[float]]:
    from playwright.sync_api import sync_playwright

    rng = random.Random(1)
    with sync_playwright() as pw:
        browser = pw.chromium.launch(executable_path=CHROMIUM, args=["--no-sandbox", "--headless", "--disable-gpu"])
        try:
            page = _page(browser, url)
            random_ts = [rng.randrange(0, int(seconds * 1e9)) for _ in range(seeks)]
            out = {"random instants": page.evaluate(MEASURE, random_ts)}
            page = _page(browser, url)  # a new browser context: nothing cached
            ticks = page.evaluate("window.annotate.state.ticks")
            start = max(1, len(ticks) // 2 - seeks // 2)
            page.evaluate("t => window.annotate.seek(t)", ticks[start - 1])
            out["one frame on"] = page.evaluate(MEASURE, ticks[start: start + seeks])
            if screenshot:
                page.screenshot(path=screenshot, full_page=True)
        finally:
            browser.close()
    return out


def _page(browser, url: str):
    page = browser.new_page(viewport={"width": 1400, "height": 1000})
    page.goto(url)
    page.wait_for_function("document.body.dataset.run === '1'", timeout=60_000)
    return page


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="python -m bench.bench_annotate_seek", description=__doc__.split("\n\n")[0])
    ap.add_argument("--seconds", type=float, default=60.0)
    ap.add_argument("--size", default="640x480")
    ap.add_argument("--fps", type=float, default=30.0)
    ap.add_argument("--seeks", type=int, default=300)
    ap.add_argument("--load", type=int, default=0, help="busy processes alongside (default 0)")
    ap.add_argument("--screenshot", metavar="PNG", help="save a screenshot of the page after the seeks")
    args = ap.parse_args(argv)
    w, h = (int(x) for x in args.size.split("x"))
    tmp = tempfile.mkdtemp(prefix="bench-annotate-")
    try:
        folder = os.path.join(tmp, "bench-session")
        n = write_session(folder, args.seconds, (w, h), args.fps)
        port = free_port()
        server = Proc(["annotate", folder, "--http", f"127.0.0.1:{port}"], os.path.join(tmp, "annotate.log"))
        try:
            wait_until(lambda: "annotation page on" in server.log() or server.p.poll() is not None, 60, "the page")
            with BusyProcesses(args.load):
                lat = measure(f"http://127.0.0.1:{port}/", args.seeks, args.seconds, args.screenshot)
        finally:
            server.close()
        print(f"annotation page, 2 views of {n} frames {w}x{h} JPEG ({args.seconds:g} s at {args.fps:g} fps), "
              f"{args.load} busy process(es): request to both frames drawn (load + decode), ms")
        for what, ms in lat.items():
            a = np.asarray(ms)
            print(f"  {what:<16} n={len(a):4d}  p50 {np.percentile(a, 50):7.2f}  p99 {np.percentile(a, 99):7.2f}  "
                  f"max {a.max():7.2f}")
    finally:
        shutil.rmtree(tmp, ignore_errors=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
