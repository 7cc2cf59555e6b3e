"""One camera client recording the simulated camera: its CPU, and its frames' stamp error.

    python -m bench.bench_camera [--seconds 20] [--size 640x480] [--fps 30] [--encode copy|h264] [--load 0,2]

For every load in ``--load`` (busy processes spinning alongside; 2 loads both cores
of a 2-core machine) it starts a coordinator, ``handle simulate camera --truth`` and
``handle client camera --format mjpeg`` (JPEG passed through, or with ``--encode h264``
encoded to H.264 by the client) as processes, records
one run of ``--seconds`` and prints:

- the client process's CPU over the run (user + system time / wall time, in % of one core);
- the stamp error of every recorded frame, ``t_ns`` minus its true instant (read back
  from the timecode burned into the picture, and checked against the simulator's
  truth file): p50, p99 and max of its absolute value, and of the read time's;
- frames recorded, and frames dropped (sequence gaps, and the driver's count).

Goals (issue 28): pass-through under 5 % of a core, H.264 under half a core; p99 under 1 ms
with two busy processes, none dropped.
"""

from __future__ import annotations

import argparse
import io
import os
import re
import shutil
import sys
import tempfile
import time

import numpy as np
import psutil

from replay.cli import read_truth
from replay.processes import BusyProcesses, Proc, endpoint, wait_until


def _handle(*args: str) -> str:
    import contextlib

    from acq_console.main import main

    out = io.StringIO()
    with contextlib.redirect_stdout(out), contextlib.redirect_stderr(out):
        code = main(list(args))
    if code:
        raise SystemExit(f"handle {' '.join(args)} failed:\n{out.getvalue()}")
    return out.getvalue()


def one_run(tmp: str, seconds: float, size: str, fps: float, encode: str = "copy") -> dict:
    ep = endpoint()
    truth_path = os.path.join(tmp, "truth.csv")
    data = os.path.join(tmp, "client")
    procs: list[Proc] = []
    try:
        server = Proc(["server", "--listen", ep, "--data", os.path.join(tmp, "server"), "--session", "s1"],
                      os.path.join(tmp, "server.log"))
        procs.append(server)
        sim = Proc(["simulate", "camera", "--rate", f"{fps:g}", "--option", f"size={size}", "--truth", truth_path],
                   os.path.join(tmp, "sim.log"))
        procs.append(sim)
        sim.wait_log("connect with:")
        address = re.search(r"camera simulator on (tcp://\S+)", sim.log()).group(1)
        server.wait_log("coordinator ready")
        client = Proc(["client", "camera", "--id", "cam", "--connect", ep, "--data", data, "--device", address,
                       "--format", "mjpeg", "--size", size, "--fps", f"{fps:g}", "--option", f"encode={encode}"],
                      os.path.join(tmp, "client.log"))
        procs.append(client)
        client.wait_log("connected, device", timeout=60)
        _handle("run", "start", "--connect", ep, "--at", "+1s")
        time.sleep(1.5)  # into the run: the device streams, the fit has warmed up
        proc = psutil.Process(client.pid)
        c0, w0 = proc.cpu_times(), time.monotonic()
        time.sleep(seconds)
        c1, w1 = proc.cpu_times(), time.monotonic()
        _handle("run", "stop", "--connect", ep)
        cpu = (c1.user + c1.system - c0.user - c0.system) / (w1 - w0)
        sim.terminate()
        wait_until(lambda: os.path.exists(truth_path), 20, "the truth file")
        return {"cpu": cpu, **stamp_errors(os.path.join(data, "s1", "run-001", "cam.mcap"), truth_path)}
    finally:
        for p in reversed(procs):
            try:
                p.close()
            except AssertionError as exc:
                print(f"warning: {exc}", file=sys.stderr)


def stamp_errors(mcap: str, truth_path: str) -> dict:
    from acq_synthetic import timecode
    from formats.camera.mcap_read import FramesMcapReader

    truth = dict(map(tuple, read_truth(truth_path).tolist()))
    err, read_err, seqs = [], [], []
    decode = _decoder()
    with FramesMcapReader(mcap) as r:
        for f in r.frames():
            t_true, seq = timecode.read(decode(f))
            if seq != f.seq or truth.get(seq) != t_true:
                raise SystemExit(f"frame {f.seq}: its timecode says seq {seq}, t {t_true}; truth {truth.get(seq)}")
            err.append(f.t_ns - t_true)
            read_err.append(f.t_read_ns - t_true)
            seqs.append(f.seq)
        dropped = r.footer.dropped if r.footer else -1
    d = np.diff(np.array(seqs))
    return {"frames": len(seqs), "gaps": int((d[d > 1] - 1).sum()), "dropped": dropped,
            "err": np.abs(np.array(err)) / 1e6, "read": np.abs(np.array(read_err)) / 1e6}


def _decoder():
    """A function from a recorded frame to its picture (JPEG by Pillow, H.264 by PyAV, in order)."""
    h264 = h264_packet = None

    def decode(f) -> np.ndarray:
        nonlocal h264, h264_packet
        if f.encoding != "h264":
            from PIL import Image

            return np.asarray(Image.open(io.BytesIO(f.data)))
        if h264 is None:
            import av

            h264, h264_packet = av.CodecContext.create("h264", "r"), av.Packet
        (picture,) = h264.decode(h264_packet(f.data))
        return picture.to_ndarray(format="rgb24")

    return decode


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="python -m bench.bench_camera", description=__doc__.split("\n\n")[0])
    ap.add_argument("--seconds", type=float, default=20.0, help="seconds of the run measured (default 20)")
    ap.add_argument("--size", default="640x480")
    ap.add_argument("--fps", type=float, default=30.0)
    ap.add_argument("--encode", choices=("copy", "h264"), default="copy",
                    help="copy: MJPEG passed through (default); h264: the client encodes H.264")
    ap.add_argument("--load", default="0,2", help="busy processes per measurement, comma separated (default 0,2)")
    args = ap.parse_args(argv)
    how = "MJPEG passed through" if args.encode == "copy" else "MJPEG encoded to H.264"
    print(f"camera client, {args.size} at {args.fps:g} fps, {how}, {args.seconds:g} s per run")
    print(f"{'load':>4} {'CPU %':>6} {'frames':>7} {'dropped':>7}   t_ns error ms p50/p99/max   "
          f"read-time error ms p50/p99/max   load avg")
    for load in (int(x) for x in args.load.split(",")):
        tmp = tempfile.mkdtemp(prefix="bench-camera-")
        try:
            with BusyProcesses(load):
                r = one_run(tmp, args.seconds, args.size, args.fps, args.encode)
        finally:
            shutil.rmtree(tmp, ignore_errors=True)
        e, rd = (np.percentile(r[k], [50, 99, 100]) for k in ("err", "read"))
        print(f"{load:>4} {100 * r['cpu']:6.2f} {r['frames']:>7} {r['gaps']:>4}/{r['dropped']:<3}"
              f"   {e[0]:6.3f} {e[1]:6.3f} {e[2]:6.3f}          {rd[0]:6.3f} {rd[1]:6.3f} {rd[2]:7.3f}"
              f"          {os.getloadavg()[0]:.1f}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
