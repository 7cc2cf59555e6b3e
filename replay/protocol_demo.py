"""``handle demo --protocol FILE``: a simulated session that follows an experiment protocol.

The local lab (:mod:`replay.lab`) records every planned run of the protocol,
each started with its experiment metadata (task, condition, participant,
repetition) as ``handle session run --yes`` would; before each run the
simulators' world switches to the run's condition
(:mod:`acq_synthetic.protocol_worlds`), so the recorded data is what the
protocol's label says: primitive P3 held in a run of condition P3, the soft
reference pressed in a run of condition soft. The session folder is then a
labelled dataset: ``handle session table DIR --condition P3 --paths`` lists
the runs of one label, for the model commands.
"""

from __future__ import annotations

import threading
from typing import TextIO

from acq_common.errors import LabError


def protocol_sources(protocol, devices: tuple[str, ...], seed: int) -> dict:
    """A :class:`ProtocolView` for every recorded device one of the protocol's worlds drives."""
    from acq_synthetic.protocol_worlds import WORLD_DEVICES, ProtocolView

    driven = {d for t in protocol.tasks for d in WORLD_DEVICES.get(t.simulation.get("world"), ())}
    if not any(t.simulation.get("world") for t in protocol.tasks):
        raise LabError(f"protocol {protocol.name} has no [task.simulation] world: it cannot be simulated")
    return {d: ProtocolView(seed) for d in devices if d in driven}


def run_protocol_demo(out_dir: str, protocol_file: str, *, seconds: float | None = None,
                      devices: tuple[str, ...] | None = None, can_bus: str = "auto", out: TextIO,
                      stop: threading.Event | None = None, seed: int = 0) -> tuple[str, bool]:
    """Record the protocol's runs from simulated devices and collect them; (session folder, interrupted)."""
    from acq_server.experiment import load_protocol, with_duration
    from acq_server.stepper import step_through

    from .lab import LocalLab

    protocol = load_protocol(protocol_file)
    if seconds is not None:
        protocol = with_duration(protocol, seconds)
    devices = tuple(devices or protocol.devices)
    sources = protocol_sources(protocol, devices, seed)
    plan = protocol.plan()
    out.write(f"handle demo: protocol {protocol.name} ({len(plan)} runs) on {len(devices)} simulated device(s): "
              f"{', '.join(devices)}; output in {out_dir}\n")
    stop = stop or threading.Event()

    with LocalLab(out_dir, devices=devices, can_bus=can_bus, sources=sources) as lab:
        out.write(f"  coordinator on {lab.endpoint}; clients connected: {', '.join(lab.clients)}\n")

        def before_run(item) -> None:
            task = protocol.task(item.task)
            lab.control({"simulation": task.simulation, "condition": item.condition, "seed": seed * 100_000 + item.item},
                        clients=list(sources))

        try:
            res = step_through(protocol, lab.coord, ask=_no_questions, out=out, auto=True, before_run=before_run,
                               stop=stop)
        except KeyboardInterrupt:
            stop.set()
            out.write("\n  interrupted: stopping and keeping what was recorded\n")
            try:
                lab.coord.run_stop(at_s=0.0)
            except Exception as exc:  # no run in progress: nothing more to keep
                out.write(f"  (stop: {exc})\n")
            res = None
        out.write("  collecting files ...\n")
        lab.collect()
        session_dir = lab.session_dir
    interrupted = res is None or res.quit
    out.write(f"labelled dataset: {session_dir}\n"
              f"  its runs by condition: handle session table {session_dir}\n")
    return session_dir, interrupted


def _no_questions(prompt: str) -> str:
    return ""
