"""Import of a camera run: ``frame_at`` over every frame of a 60 s run.

    python -m bench.bench_frames [--seconds 60] [--size 640x480] [--fps 30]

Writes a camera run (the simulated camera's pictures, JPEG, through the camera files'
writers) of ``--seconds``, then times ``importers.frames.load_frames`` (finding every
frame) and ``frame_at`` at every frame's instant (reading and decoding it), and prints
frames per second of each.
"""

from __future__ import annotations

import argparse
import io
import os
import shutil
import sys
import tempfile
import time

from acq_synthetic import timecode
from acq_synthetic.camera_world import CameraScene
from formats.camera import CameraHeader, EncodedFrame
from formats.camera.files import CameraFiles


def write_run(stem: str, seconds: float, size: tuple[int, int], fps: float) -> int:
    from PIL import Image

    w, h = size
    header = CameraHeader(device="camera", streams=["camera/color"],
                          sensors={"camera/color": {"encoding": "jpeg", "width": w, "height": h, "fps": fps}})
    scene = CameraScene("grasp")
    t0 = time.time_ns()
    n = int(seconds * fps)
    with CameraFiles(stem, header) as files:
        for k in range(n):
            t = t0 + int(k * 1e9 / fps)
            buf = io.BytesIO()
            Image.fromarray(timecode.burn(scene.colour(t / 1e9, w, h), t, k)).save(buf, format="JPEG", quality=80)
            files.write(EncodedFrame("camera/color", t, k, buf.getvalue(), "jpeg", t))
    return n


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="python -m bench.bench_frames", description=__doc__.split("\n\n")[0])
    ap.add_argument("--seconds", type=float, default=60.0)
    ap.add_argument("--size", default="640x480")
    ap.add_argument("--fps", type=float, default=30.0)
    args = ap.parse_args(argv)
    w, h = (int(x) for x in args.size.split("x"))
    tmp = tempfile.mkdtemp(prefix="bench-frames-")
    try:
        stem = os.path.join(tmp, "cam")
        n = write_run(stem, args.seconds, (w, h), args.fps)
        from importers.frames import load_frames

        t0 = time.perf_counter()
        series = load_frames(stem + ".mcap")["camera/color"]
        t1 = time.perf_counter()
        for t in series.t_ns.tolist():
            series.frame_at(t)
        t2 = time.perf_counter()
        size = os.path.getsize(stem + ".mcap")
        print(f"{n} frames {w}x{h} JPEG ({args.seconds:g} s at {args.fps:g} fps, {size / 1e6:.1f} MB): "
              f"load_frames {n / (t1 - t0):,.0f} frames/s ({t1 - t0:.3f} s), "
              f"frame_at over every frame {n / (t2 - t1):,.0f} frames/s ({t2 - t1:.1f} s)")
    finally:
        shutil.rmtree(tmp, ignore_errors=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
