"""A demo session with two camera views, for the annotation page's tests.

:func:`record_camera_session` is the one place that makes it. Run 1 is ``handle demo``'s
own recording (:func:`replay.demo.run_demo` with the CyberGlove, as ``handle demo --devices
cyberglove`` makes it: a coordinator, the simulated glove and its client, and the demo's two
simulated cameras ``cam-left`` and ``cam-right``, each burning its true instant and frame
number into every picture, recorded by a camera client each). Run 2 is a run without
cameras, recorded the way a lab adds a run to a session it has collected: the local lab
comes up again on the same session (a new coordinator adopts ``session.json``) with the
glove alone, records a run with a note and collects it. So the run without cameras is a
real recording whose manifest lists no camera, not a run whose camera files were taken
away (that would be a loss, which the session must report).
"""

from __future__ import annotations

import io
import os
from pathlib import Path

from replay.demo import camera_ids, run_demo
from replay.lab import LocalLab
from replay.processes import wait_until

CAMERAS = camera_ids(2)
GLOVE = "cyberglove"
NOTE = "cube slipped"
DEMO_SECONDS = 3.0
PLAIN_RUN_SECONDS = 1.0
START_IN_S = 0.5
STATE_TIMEOUT_S = 15.0


def record_camera_session(tmp: Path, seconds: float = DEMO_SECONDS) -> str:
    """Record the session in ``tmp`` (demo run 1 with cameras, run 2 the glove alone); return its folder."""
    out = io.StringIO()
    demo = run_demo(str(tmp), seconds=seconds, runs=1, devices=(GLOVE,), models=False, out=out, cameras=len(CAMERAS))
    bad = [(r.run, r.client, r.verdict) for r in demo.rows if r.verdict != "complete"]
    assert not bad and not demo.problems, (bad, demo.problems, out.getvalue())
    name = os.path.basename(demo.session_dir)
    with LocalLab(str(tmp), ids={GLOVE: GLOVE}, session=name) as lab:
        assert lab.session_dir == demo.session_dir
        coord = lab.coord
        started = coord.run_start(name="glove-alone", at_s=START_IN_S)
        assert started["run"] == 2 and all(r.get("ok") for r in started["clients"].values()), started
        # a note is refused before the run is under way
        wait_until(lambda: (coord.status()["clients"][GLOVE].get("status") or {}).get("state") == "recording",
                   STATE_TIMEOUT_S, f"{GLOVE} recording")
        coord.note(NOTE)
        stopped = coord.run_stop(at_s=PLAIN_RUN_SECONDS)
        assert stopped["clients"][GLOVE]["coverage"]["verdict"] == "complete", stopped
        collected = lab.collect()["clients"][GLOVE]
        assert collected["ok"] and not collected["unclean"], collected
    return demo.session_dir

