"""A collected session with two camera views, for the annotation page's tests.

:func:`record_camera_session` is the one place that makes it: a real coordinator
(``handle server``), two simulated cameras (``handle simulate camera``, each burning its
true instant and frame number into every picture) recorded by two ``handle client
camera`` processes, and a simulated CyberGlove client; run 1 has all three (and a note),
run 2 the glove alone (a run without cameras); then ``handle collect``. Once ``handle
demo`` records cameras, this function can return a demo session instead.
"""

from __future__ import annotations

import os
from pathlib import Path

from tests.support.zenoh_router import Lab, Proc, handle
from tests.test_coordinator import _wait_state
from tests.test_simulate_cli import SimProcess

CAMERAS = ("cam_left", "cam_right")
GLOVE = "glove"
SIZE = "320x240"
FPS = 30


def record_camera_session(tmp: Path, seconds: float = 4.0) -> str:
    """Record and collect the session in ``tmp``; return its folder."""
    started: list[Proc] = []
    sims: list[SimProcess] = []

    def start(args, log, env=None, preexec_fn=None, wrap=None) -> Proc:
        p = Proc(args, log, env, preexec_fn, wrap)
        started.append(p)
        return p

    lab = Lab(tmp, start)
    try:
        lab.start_server()
        lab.start_client(GLOVE)
        for n, cid in enumerate(CAMERAS, 1):
            sim = SimProcess("camera", "--rate", str(FPS), "--option", f"size={SIZE}", "--option",
                             f"serial=SIMCAM-{n:04d}")
            sims.append(sim)
            address = sim.wait_for(r"camera simulator on (tcp://\S+)").group(1)
            start(["client", "camera", "--id", cid, "--connect", lab.endpoint, "--data", lab.client_dir(cid),
                   "--device", address, "--format", "mjpeg", "--size", SIZE, "--fps", str(FPS)],
                  str(tmp / f"{cid}.log")).wait_log("connected, device")
        for cid in (GLOVE, *CAMERAS):
            _wait_state(lab, cid, "idle")
        _run(lab, seconds, note="cube slipped")
        _run(lab, 2.0, "--client", GLOVE)
        code, out, err = handle("collect", "--connect", lab.endpoint)
        assert code == 0, out + err
    finally:
        for p in reversed(started):
            try:
                p.close()
            except AssertionError:
                pass
        for sim in sims:
            sim.close()
        lab.close()
    return os.path.join(lab.server_dir, "s1")


def _run(lab: Lab, seconds: float, *extra: str, note: str = "") -> None:
    code, out, err = handle("run", "start", "--connect", lab.endpoint, "--at", "+0.5s", *extra)
    assert code == 0, out + err
    _wait_state(lab, GLOVE, "recording")
    if note:
        code, out, err = handle("run", "note", "--connect", lab.endpoint, note)
        assert code == 0, out + err
    code, out, err = handle("run", "stop", "--connect", lab.endpoint, "--at", f"+{seconds}s")
    assert code == 0 and " complete " in out, out + err
    _wait_state(lab, GLOVE, "idle")
