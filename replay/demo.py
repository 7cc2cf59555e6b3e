"""``handle demo``: the whole system on one machine, nothing to configure.

Starts a coordinator (embedded router on loopback), the five device
simulators and five clients (see :mod:`replay.lab`), and simulated cameras
with a camera client each (``handle demo`` records two: :data:`CAMERA_IDS`),
records ``runs`` runs of ``seconds`` each with scheduled starts, collects them
into the session folder, imports and aligns them, and prints a summary per
client. Ctrl-C stops the current run cleanly and keeps everything recorded so far.

The cameras (``cam-left`` and ``cam-right``, two views of one scene side by side,
as the annotation of two synchronized views needs) take 320x240 pictures at
30 fps, passed through as the camera's JPEG (``CAMERA_SIZE``, the simulator's
and driver's defaults otherwise). They draw the world the devices record
(``--scenario grasp|softness``; the grasp world, of no device, with ``none``), so
the hand in the pictures is the hand the glove and the pad measure.
"""

from __future__ import annotations

import argparse
import os
import sys
import threading
import time
from dataclasses import dataclass, field
from typing import Any, TextIO

from acq_common.transports import CAN
from formats.catalog import DEFAULT_FRAME_STREAMS, DEFAULT_STREAMS, DEVICE_TITLES, DEVICES, default_streams

DEFAULT_OUT = "demo-out"
CAMERA_IDS = ("cam-left", "cam-right")  # the client ids of the first two cameras; more are cam-3, cam-4, ...
DEMO_CAMERAS = 2  # what handle demo records without --cameras
MAX_CAMERAS = 4
CAMERA_SIZE = "320x240"
CAMERA_FPS = 30.0
CAMERA_SCENES = ("grasp", "softness")  # the worlds a camera draws (acq_synthetic.camera_world.SCENES)


def camera_ids(n: int) -> tuple[str, ...]:
    """The client ids of ``n`` demo cameras."""
    return (CAMERA_IDS + tuple(f"cam-{k}" for k in range(len(CAMERA_IDS) + 1, n + 1)))[:n]


def camera_options(n: int, scenario: str | None, seed: int) -> dict[str, dict[str, Any]]:
    """Client id -> simulator options of ``n`` demo cameras drawing ``scenario``'s world."""
    scene = scenario if scenario in CAMERA_SCENES else CAMERA_SCENES[0]
    return {cid: {"size": CAMERA_SIZE, "rate_hz": CAMERA_FPS, "scene": scene, "seed": seed} for cid in camera_ids(n)}


def main_stream(device: str) -> str:
    """The stream a device's progress and summary count: its first default stream ('' unknown)."""
    try:
        return default_streams(device)[0]
    except (KeyError, IndexError, ValueError):
        return ""


@dataclass
class ClientSummary:
    """One client's share of a session, after import and alignment."""

    run: int
    client: str
    device: str
    samples: int
    rate_hz: float
    nominal_hz: float
    dropped: int
    parse_errors: int
    offset_ms: float | None
    error_ms: float | None
    closed: str
    verdict: str = ""  # the coordinator's coverage verdict: complete, or incomplete: reasons


@dataclass
class DemoResult:
    session_dir: str
    can_bus: str  # vcan | virtual: the CAN devices' bus ('' without one)
    rows: list[ClientSummary] = field(default_factory=list)
    interrupted: bool = False
    problems: list[str] = field(default_factory=list)
    plots: list[str] = field(default_factory=list)
    exploration: dict[int, dict] = field(default_factory=dict)  # run -> report (scenario explore)


def summarize(session_dir: str) -> tuple[list[ClientSummary], list[str]]:
    """Import every collected file of the session, align it, and summarise per run and client."""
    from formats.catalog import stream
    from importers import load_session
    from importers.align import align_recording

    session = load_session(session_dir, strict=False)
    verdicts = _verdicts(session_dir)
    rows, problems = [], list(session.problems)
    for number, cid, rec in session.recordings():
        aligned = align_recording(rec, missing="keep")
        main = DEFAULT_STREAMS[rec.device][0]
        data = aligned.streams.get(main)
        n = len(data) if data is not None else 0
        span = (data.t_ns[-1] - data.t_ns[0]) / 1e9 if data is not None and n > 1 else 0.0
        offsets = [c for c in rec.clock if c.kind == "offset" and c.offset_ns is not None]
        last = offsets[-1] if offsets else None
        foot = rec.footer
        rows.append(ClientSummary(
            run=number, client=cid, device=rec.device, samples=n,
            rate_hz=(n - 1) / span if span > 0 else 0.0, nominal_hz=stream(main).rate_hz,
            dropped=foot.dropped if foot else 0, parse_errors=foot.parse_errors if foot else 0,
            offset_ms=last.offset_ns / 1e6 if last and last.offset_ns is not None else None,
            error_ms=last.error_ns / 1e6 if last and last.error_ns is not None else None,
            closed=foot.closed if foot else "cut (no footer)",
            verdict=verdicts.get((number, cid), "no verdict (not in the manifest)"),
        ))
    for run in session:
        rows += [_camera_row(run.number, cid, cam, verdicts) for cid, cam in sorted(run.cameras.items())]
    rows.sort(key=lambda r: (r.run, r.client))
    return rows, problems


def _camera_row(number: int, cid: str, cam, verdicts: dict[tuple[int, str], str]) -> ClientSummary:
    """A camera client's row: its main stream's frames (the camera's own clock, as recorded: the
    coordinator's alignment is of samples), drops counted from the frames' sequence numbers."""
    from formats.catalog import encoded_stream

    main = DEFAULT_FRAME_STREAMS[cam.device][0]
    frames = cam.streams.get(main) or next(iter(cam.streams.values()), None)
    n = len(frames) if frames is not None else 0
    span = (frames.t_ns[-1] - frames.t_ns[0]) / 1e9 if frames is not None and n > 1 else 0.0
    offsets = [c for c in cam.clock if c.kind == "offset" and c.offset_ns is not None]
    last = offsets[-1] if offsets else None
    foot = cam.footer
    return ClientSummary(
        run=number, client=cid, device=cam.device, samples=n, rate_hz=(n - 1) / span if span > 0 else 0.0,
        nominal_hz=encoded_stream(frames.stream if frames is not None else main).rate_hz,
        dropped=foot.dropped if foot else 0, parse_errors=foot.parse_errors if foot else 0,
        offset_ms=last.offset_ns / 1e6 if last and last.offset_ns is not None else None,
        error_ms=last.error_ns / 1e6 if last and last.error_ns is not None else None,
        closed=foot.closed if foot else "cut (no footer)",
        verdict=verdicts.get((number, cid), "no verdict (not in the manifest)"))


def _verdicts(session_dir: str) -> dict[tuple[int, str], str]:
    """(run, client) -> the coordinator's coverage verdict from ``session.json``."""
    import json

    from acq_common.folders import MANIFEST
    from formats.coverage import summary_line

    try:
        with open(os.path.join(session_dir, MANIFEST), encoding="utf-8") as f:
            runs = json.load(f).get("runs", [])
    except (OSError, ValueError):
        return {}
    return {(r["number"], cid): summary_line(c["coverage"])
            for r in runs for cid, c in r.get("clients", {}).items() if c.get("coverage")}


def format_table(rows: list[ClientSummary]) -> str:
    head = f"{'run':>3}  {'client':<12} {'samples':>8} {'rate Hz':>9} {'nominal':>8} {'drops':>6} {'errors':>6} " \
           f"{'offset ms':>10} {'± ms':>7}  {'closed':<8} coverage"
    lines = [head, "-" * len(head)]
    for r in rows:
        off = f"{r.offset_ms:10.3f}" if r.offset_ms is not None else f"{'-':>10}"
        err = f"{r.error_ms:7.3f}" if r.error_ms is not None else f"{'-':>7}"
        lines.append(f"{r.run:>3}  {r.client:<12} {r.samples:>8} {r.rate_hz:>9.1f} {r.nominal_hz:>8.0f} "
                     f"{r.dropped:>6} {r.parse_errors:>6} {off} {err}  {r.closed:<8} {r.verdict}")
    return "\n".join(lines)


PROGRESS_EVERY_S = 2.0  # when the output is not a terminal: a progress line this often


def _progress(out: TextIO):
    """Live progress: elapsed run time and samples so far per client; one line rewritten in
    place on a terminal, a new line every PROGRESS_EVERY_S elsewhere (a log, a pipe, CI)."""
    tty = out.isatty()
    last = [0.0]

    def tick(run: int, elapsed: float, total: float, status: dict[str, Any]) -> None:
        if not tty and (elapsed <= 0.0 or elapsed - last[0] < PROGRESS_EVERY_S):
            return  # before the scheduled start nothing has been recorded yet
        last[0] = elapsed
        parts = []
        for cid, entry in status["clients"].items():
            st = entry.get("status") or {}
            counts = (st.get("run") or {}).get("counts") or {}
            n = counts.get(main_stream(st.get("device") or ""), {}).get("count", 0)
            parts.append(f"{cid} {n}" + ("" if entry["alive"] else " LOST"))
        line = f"  run {run}: {min(elapsed, total):4.1f} s of {total:g} s  samples so far: " + ", ".join(parts)
        out.write(("\r" + line + "   ") if tty else line + "\n")
        out.flush()

    return tick


def run_line(result: dict[str, Any]) -> str:
    """The line that closes a run: its number, and per client the samples (a camera's: frames) of
    its main stream and how its file closed."""
    stop = result.get("stop") or {}
    mains = {d[0] for d in (*DEFAULT_STREAMS.values(), *DEFAULT_FRAME_STREAMS.values())}
    parts = []
    for cid, r in (stop.get("clients") or {}).items():
        counts = r.get("counts") or {}
        main = next((s for s in counts if s in mains), None)
        n = counts[main]["count"] if main else 0
        closed = r.get("closed") or "?"
        parts.append(f"{cid} {n}" + ("" if closed == "clean" else f" ({closed})"))
    return f"  run {stop.get('run', '?')} recorded: " + (", ".join(parts) or "no client") + " samples"


def run_demo(out_dir: str = DEFAULT_OUT, *, seconds: float = 5.0, runs: int = 2, devices: tuple[str, ...] = DEVICES,
             can_bus: str = "auto", models: bool = True, out: TextIO = sys.stdout,
             stop: threading.Event | None = None, scenario: str | None = None, seed: int = 0,
             cameras: int = 0) -> DemoResult:
    """Record ``runs`` runs from simulated devices, collect, import and summarise them.

    ``cameras`` simulated cameras are recorded beside the devices (client ids
    :func:`camera_ids`; ``handle demo`` asks for :data:`DEMO_CAMERAS`).

    ``scenario`` ("grasp" or "softness") drives its devices with a simulated
    physical scenario (``acq_models.demo.scenario_sources``) instead of the
    built-in signals, and the models are scored against its ground truth.
    A scenario of :data:`SCENARIO_DEMOS` ("explore") runs a lab of its own.
    """
    from .lab import LabError, LocalLab
    from .simulators import devices_on

    if scenario in SCENARIO_DEMOS:
        if cameras:
            raise LabError(f"the {scenario} demo records no cameras yet (--cameras 0)")
        return SCENARIO_DEMOS[scenario](out_dir, seconds=seconds, runs=runs, devices=devices, out=out,
                                        stop=stop or threading.Event(), seed=seed)
    stop = stop or threading.Event()
    interrupted = False
    if not 0 <= cameras <= MAX_CAMERAS:
        raise LabError(f"the demo records 0 to {MAX_CAMERAS} cameras, not {cameras}")
    with_cameras = f" and {cameras} camera(s)" if cameras else ""
    out.write(f"handle demo: {len(devices)} simulated devices{with_cameras}, {runs} run(s) of {seconds:g} s, "
              f"output in {out_dir}\n")
    sources = _scenario_sources(scenario, seed, devices, out) if scenario else {}
    sim_options = camera_options(cameras, scenario, seed)
    ids = {**{d: d for d in devices}, **dict.fromkeys(sim_options, "camera")}
    with LocalLab(out_dir, ids=ids, can_bus=can_bus, sources=sources, sim_options=sim_options) as lab:
        for device in (d for d in devices if d in devices_on(CAN)):
            where = ("a real SocketCAN vcan0 (client in its own process)" if lab.can_bus_used == "vcan" else
                     "python-can's virtual bus (no vcan0 here; simulator and client share a process of their own)")
            out.write(f"  {DEVICE_TITLES[device]} on {where}\n")
        if sim_options:
            scene = next(iter(sim_options.values()))["scene"]
            out.write(f"  cameras {', '.join(sim_options)}: {CAMERA_SIZE} at {CAMERA_FPS:g} fps, JPEG passed through, "
                      f"drawing the {scene} world\n")
        out.write(f"  coordinator on {lab.endpoint}; clients connected: {', '.join(lab.clients)}\n")
        for k in range(runs):
            try:
                recorded = lab.record(seconds, name=f"demo-{k + 1}", on_tick=_progress(out), stop=stop)
            except KeyboardInterrupt:
                interrupted = True
                out.write("\n  interrupted: stopping the run and keeping what was recorded\n")
                _stop_quietly(lab)
                break
            out.write(("\n" if out.isatty() else "") + run_line(recorded) + "\n")
            if stop.is_set():
                interrupted = True
                break
        out.write("  collecting files ...\n")
        lab.collect()
        session_dir = lab.session_dir
        bus = lab.can_bus_used
    rows, problems = summarize(session_dir)
    result = DemoResult(session_dir, bus, rows, interrupted, problems)
    bad = [r for r in rows if not r.verdict.startswith("complete")]
    if models and bad:
        out.write("  the models below are given incomplete recordings: "
                  + ", ".join(f"run {r.run} {r.client}" for r in bad) + "\n")
    if models:
        result.plots = _run_models(session_dir, out, scenario, seed)
    out.write("\n" + format_table(rows) + "\n")
    if bad:
        out.write(f"  INCOMPLETE: {len(bad)} recording(s) do not hold their whole run (see the coverage column)\n")
    for p in problems:
        out.write(f"  problem: {p}\n")
    out.write(f"\nsession folder: {session_dir}" + (" (plots are below it)" if result.plots else "") + "\n")
    return result


def _stop_quietly(lab) -> None:
    try:
        lab.coordinator.run_stop(at_s=0.0)
    except Exception as exc:  # already stopped or no run: nothing more to keep
        print(f"  (stop: {exc})", file=sys.stderr)


def _scenario_sources(scenario: str, seed: int, devices: tuple[str, ...], out: TextIO) -> dict:
    """The scenario's sources for the devices recorded (client id = device name)."""
    from acq_synthetic.worlds import SCENARIO_DEVICES, describe_scenario, scenario_sources

    from .lab import LabError

    sources = {d: s for d, s in scenario_sources(scenario, seed=seed).items() if d in devices}
    if not sources:
        raise LabError(f"scenario {scenario} drives {' and '.join(SCENARIO_DEVICES[scenario])}; "
                       f"none of them is among the devices")
    out.write(f"  scenario {scenario}: {describe_scenario(scenario)}\n")
    return sources


def _run_models(session_dir: str, out: TextIO, scenario: str | None = None, seed: int = 0) -> list[str]:
    """Run the models on the demo data."""
    from acq_models.demo import run_on_session

    plots = run_on_session(session_dir, scenario, out=out, seed=seed)
    for p in plots:
        out.write(f"  plot: {os.path.relpath(p, session_dir)}\n")
    return plots


# -- scenarios with a lab of their own ------------------------------------------------------
def _explore_demo(out_dir: str, *, seconds: float, runs: int, devices: tuple[str, ...], out: TextIO,
                  stop: threading.Event, seed: int) -> DemoResult:
    """The live exploration loop end to end (:mod:`replay.explore_lab`), then the usual summary."""
    from acq_models.exploration.demo import format_report

    from .explore_lab import explore_in_lab

    out.write(f"handle demo: the live exploration loop on simulated tekscan + polhemus, {runs} run(s) of "
              f"{seconds:g} s, output in {out_dir}\n")
    found = explore_in_lab(out_dir, seconds=seconds, runs=runs, seed=seed, devices=devices, out=out, stop=stop,
                           on_tick=_progress(out))
    rows, problems = summarize(found.session_dir)
    result = DemoResult(found.session_dir, "", rows, found.interrupted, problems + found.problems,
                        exploration=found.reports)
    out.write("\n" + format_table(rows) + "\n")
    for p in result.problems:
        out.write(f"  problem: {p}\n")
    for run, report in found.reports.items():
        out.write("\n" + "\n".join(format_report(run, report)) + "\n")
    out.write(f"\nsession folder: {found.session_dir} (exploration.json holds every press and target)\n")
    return result


# Scenarios that run a lab of their own instead of recording and modelling afterwards.
SCENARIO_DEMOS = {"explore": _explore_demo}


# -- command line ----------------------------------------------------------------------
def register(subparsers) -> None:
    p = subparsers.add_parser(
        "demo", help="record a session from five simulated devices and two cameras, all on this machine",
        description="Start a coordinator, the five device simulators, two simulated cameras and their acquisition "
                    "clients locally, "
                    "record runs with scheduled starts, collect, import and align them, run the models and "
                    "print a summary. By default the Tekscan glove and the CyberGlove see a simulated hand "
                    "holding seven grasps in turn (--scenario grasp), so the grasp model's answer can be "
                    "checked against what the hand did. Ctrl-C stops cleanly and keeps what was recorded.",
    )
    p.add_argument("--seconds", type=float, default=None,
                   help="length of each run (default 8 with --scenario grasp|softness, 30 with explore, "
                        "5 with --scenario none)")
    p.add_argument("--runs", type=int, default=2, help="number of runs (default 2)")
    p.add_argument("--out", default=DEFAULT_OUT, help=f"output folder (default ./{DEFAULT_OUT})")
    p.add_argument("--devices", default=",".join(DEVICES), help="comma-separated devices (default: all five)")
    p.add_argument("--rubik", choices=("auto", "vcan", "virtual"), default="auto",
                   help="CAN bus for the cube: vcan0 if the kernel has one (auto), or python-can's virtual bus")
    p.add_argument("--no-models", action="store_true", help="do not run the models on the recorded data")
    p.add_argument("--cameras", type=int, metavar="N",
                   help=f"simulated cameras recorded beside the devices, each by a camera client (default "
                        f"{DEMO_CAMERAS}: {' and '.join(CAMERA_IDS)}, two views side by side; more are cam-3 ... "
                        f"up to {MAX_CAMERAS}; 0: none). {CAMERA_SIZE} at {CAMERA_FPS:g} fps, the camera's JPEG "
                        "passed through; they draw the scenario's world (the grasp world with --scenario none). "
                        "Not with --protocol or --scenario explore")
    p.add_argument("--scenario", choices=(*SCENARIO_CHOICES, "none"),
                   help="the simulated world the devices record, and the models are scored on: grasp "
                        "(tekscan, cyberglove: seven grasp primitives; the default when either is recorded), "
                        "softness (tekscan, polhemus: presses on a soft|hard object), explore (tekscan, "
                        "polhemus: the live exploration loop chooses where each next press goes), or none "
                        "(the built-in test signals, no ground truth)")
    p.add_argument("--seed", type=int, default=0, help="seed of the scenario (default 0)")
    p.add_argument("--protocol", help="record the runs of this experiment protocol (file or shipped name) from a "
                                      "simulated world that follows it: a labelled dataset (--seconds shortens each run)")
    p.set_defaults(func=_cmd_demo)


SCENARIO_CHOICES = ("grasp", "softness", "explore")
DEFAULT_SCENARIO = "grasp"


def _scenario_of(choice: str | None, devices: tuple[str, ...]) -> str | None:
    """The scenario asked for; without one the grasp world when it has a device to drive."""
    if choice == "none":
        return None
    if choice is None:
        from acq_synthetic.worlds import SCENARIO_DEVICES

        return DEFAULT_SCENARIO if set(SCENARIO_DEVICES[DEFAULT_SCENARIO]) & set(devices) else None
    return choice


def _cmd_protocol_demo(args: argparse.Namespace, devices: tuple[str, ...]) -> int:
    from .protocol_demo import run_protocol_demo

    if args.scenario not in (None, "none"):
        raise SystemExit("handle demo: --protocol and --scenario do not go together (the protocol says what happens)")
    if args.seconds is not None and args.seconds <= 0:
        raise SystemExit("handle demo: --seconds must be > 0")
    t0 = time.monotonic()
    explicit = args.devices != ",".join(DEVICES)
    _, interrupted = run_protocol_demo(args.out, args.protocol, seconds=args.seconds,
                                       devices=devices if explicit else None, can_bus=args.rubik,
                                       out=sys.stdout, seed=args.seed)
    print(f"done in {time.monotonic() - t0:.1f} s" + (" (interrupted)" if interrupted else ""))
    return 130 if interrupted else 0


def _cmd_demo(args: argparse.Namespace) -> int:
    import logging

    from acq_common.cli import setup_logging
    from formats.catalog import check_device

    setup_logging(logging.WARNING)
    devices = tuple(check_device(d.strip()) for d in args.devices.split(",") if d.strip())
    if args.protocol:
        if args.cameras:
            raise SystemExit("handle demo: a --protocol demo records no cameras yet (--cameras 0)")
        return _cmd_protocol_demo(args, devices)
    args.scenario = _scenario_of(args.scenario, devices)
    if args.seconds is None:
        from acq_synthetic.worlds import RECOMMENDED_RUN_S

        args.seconds = RECOMMENDED_RUN_S[args.scenario] if args.scenario else 5.0
    if args.seconds <= 0 or args.runs < 1:
        raise SystemExit("handle demo: --seconds must be > 0 and --runs >= 1")
    if args.cameras is None:
        args.cameras = 0 if args.scenario in SCENARIO_DEMOS else DEMO_CAMERAS
    if not 0 <= args.cameras <= MAX_CAMERAS:
        raise SystemExit(f"handle demo: --cameras must be 0 to {MAX_CAMERAS}, not {args.cameras}")
    t0 = time.monotonic()
    result = run_demo(args.out, seconds=args.seconds, runs=args.runs, devices=devices, can_bus=args.rubik,
                      models=not args.no_models, scenario=args.scenario, seed=args.seed, cameras=args.cameras)
    print(f"done in {time.monotonic() - t0:.1f} s" + (" (interrupted)" if result.interrupted else ""))
    if result.interrupted:
        return 130
    return 3 if any(not r.verdict.startswith("complete") for r in result.rows) else 0
