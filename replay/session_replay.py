"""``handle replay``: re-run a recorded session without the hardware.

For every client file of a run, a simulator of its device plays the recorded
frames back through the real wire protocol at the recorded timing (scaled by
``speed``); real clients record them again under a coordinator, and the result
is a new session. ``check`` compares the new recordings with the originals:
values identical sample for sample (device counters included: simulators
replay them as recorded, so the replayed devices' clocks run as the recorded
ones did), and relative timing — each sample's time since the stream's first
sample, original (divided by the speed) against replayed, up to one constant
shift (the median difference) — within 2 ms for 99 % of samples. Timing is
judged on ``t_ns``, the devices' clocks mapped to host time (docs/time.md),
which a busy host does not disturb; the same comparison of the read times
(``t_read_ns``, which carry the host's scheduling) is printed beside it. A
stream stamped from its device's counter is held to the original's device-clock
instants (:func:`replay.recorded.device_instants`, what its simulator plays);
how far the original's own ``t_ns`` lay from them is printed too.

A camera's recording is played back through simulated cameras, one per recorded
stream (:mod:`replay.recorded_frames`: a stereo pair's two, a depth camera's colour
and depth), opened by one client as the original was: its recorded JPEG frames, bytes
and sequence numbers unchanged (depth served as the Z16 it was captured as), at their
recorded spacing; the check (:mod:`replay.frames_check`) compares every stream's
frames, their numbers and pictures, their relative timing by the same rule, and how
the streams' frames pair.

All simulators of a run count their schedules from one common instant, set
after the run's scheduled start, so no replayed sample falls before the cut
and the devices keep their recorded timing relative to each other.
"""

from __future__ import annotations

import argparse
import inspect
import logging
import os
import sys
import time
from dataclasses import dataclass, field
from typing import TextIO

import numpy as np

from acq_clients.devices import driver_class
from acq_common.errors import FormatError
from acq_common.folders import find_runs, run_dir, run_number
from formats.camera.files import sniff
from formats.recording import Recording, StreamData
from importers.frames import CameraRecording, load_camera
from importers.session import pick_files

from .checks import (
    TIMING_TOLERANCE_MS,
    StreamCheck,
    count_problems,
    format_checks,
    missing_stream,
    relative_timing_error_ms,
    timing_check,
)
from .frames_check import compare_frames
from .recorded import RecordedSource, ReplayError, device_instants
from .recorded_frames import RecordedCamera, load_replayable

log = logging.getLogger("handle.replay")

# From the run's prepare to its scheduled start; the first replayed record follows EDGE_S after the
# start and the run stops EDGE_S after the last scheduled one, so the replayed run is judged by the
# coordinator as its original was (first and last samples within two periods of the edges, the count
# against rate x duration), also at speed 10, where a period is a tenth.
START_IN_S = 1.2
EDGE_S = 0.005
ANCHOR_AHEAD_S = 0.5  # the simulators (other processes) learn their anchor at least this long before it
PROVISIONAL_LEAD_S = 30.0


@dataclass
class ReplayResult:
    session_dir: str
    runs: list[int] = field(default_factory=list)
    skipped: list[str] = field(default_factory=list)
    checks: list[StreamCheck] = field(default_factory=list)

    @property
    def ok(self) -> bool:
        return all(c.ok for c in self.checks)


def source_runs(path: str) -> dict[int, str]:
    """Run folders to replay: the folder itself if it is a run, else every run of the session."""
    path = os.path.abspath(path)
    if not os.path.isdir(path):
        raise ReplayError(f"{path}: not a session or run folder")
    number = run_number(os.path.basename(path.rstrip(os.sep)))
    if number is not None:
        return {number: path}
    runs = find_runs(path)
    if not runs:
        raise ReplayError(f"{path}: no run-NNN folders with recordings")
    return runs


def load_run(run_dir: str, *, skip_bad: bool, skipped: list[str]) -> dict[str, Recording | CameraRecording]:
    """Every client recording of a run (a camera's too), validated and strictly read: any damage
    (also in parts a read does not need, such as indexes) stops the replay, or with ``skip_bad``
    skips the file."""
    from formats import validate
    from importers import load

    chosen, _ = pick_files(run_dir, kind="all")
    out: dict[str, Recording | CameraRecording] = {}
    for cid, path in sorted(chosen.items()):
        try:
            problems = validate(path)
            if problems:
                raise ReplayError(f"{len(problems)} problem(s), first: {problems[0]}")
            if sniff(path) is not None:
                out[cid] = load_replayable(path)
                continue
            rec = load(path, strict=True)
            RecordedSource(rec)  # fails early for a file with nothing to replay
        except (FormatError, ReplayError) as exc:
            if not skip_bad:
                raise ReplayError(f"cannot replay {path}: {exc}") from exc
            log.warning("skipping %s: %s", path, exc)
            skipped.append(f"{path}: {exc}")
            continue
        out[cid] = rec
    if not out:
        raise ReplayError(f"{run_dir}: nothing left to replay")
    return out


def replay_session(path: str, out_dir: str, *, speed: float = 1.0, check: bool = False, skip_bad: bool = False,
                   out: TextIO = sys.stdout) -> ReplayResult:
    """Replay every run under ``path`` into a new session under ``out_dir``."""
    from .lab import LocalLab

    runs = source_runs(path)
    session_name = "replay-" + time.strftime("%Y%m%d-%H%M%S")
    result = ReplayResult(session_dir="")
    for number, source_dir in sorted(runs.items()):
        originals = load_run(source_dir, skip_bad=skip_bad, skipped=result.skipped)
        sources = {cid: source_of(rec, speed) for cid, rec in originals.items()}
        duration = max(s.duration_s for s in sources.values())
        out.write(f"replaying run {number} ({', '.join(sources)}; {duration:.1f} s at speed {speed:g})\n")
        lab = LocalLab(out_dir, ids={cid: rec.device for cid, rec in originals.items()},
                       sources={c: s.nodes if isinstance(s, RecordedCamera) else s for c, s in sources.items()},
                       schedules={c: s.schedule for c, s in sources.items() if isinstance(s, RecordedSource)},
                       client_options={cid: replay_driver_options(rec.device, speed) for cid, rec in originals.items()},
                       session=session_name)
        with lab:
            # A provisional anchor far enough out that nothing is sent before the run's start is
            # known (a busy host can take a second to prepare); the real one follows the start.
            anchor = [time.monotonic() + PROVISIONAL_LEAD_S]
            for c in lab.clients.values():
                c.set_anchor(anchor[0])

            anchor_ns = [0]  # the same instant on the coordinator's clock

            def started(at_ns: int) -> None:
                now_mono, now_ns = time.monotonic(), lab.coord.clock()
                ahead = max((at_ns - now_ns) / 1e9 + EDGE_S, ANCHOR_AHEAD_S)  # a late start starts late
                anchor[0], anchor_ns[0] = now_mono + ahead, now_ns + int(ahead * 1e9)
                for c in lab.clients.values():
                    c.set_anchor(anchor[0])

            # Stop once every simulator has sent its whole schedule (a busy host can make them
            # run late), at the instant the schedule ended; the longest allowed is twice the recording.
            lab.record(2 * duration + 2.0, name=f"replay-{number}", start_in_s=START_IN_S,
                       until=lambda: _all_sent(lab, sources, anchor[0] + duration), on_started=started,
                       stop_at=lambda: anchor_ns[0] + int((duration + EDGE_S) * 1e9))
            lab.collect()
            result.session_dir = lab.session_dir
            new_number = lab.coord.session.runs[-1]["number"]
        result.runs.append(new_number)
        if check:
            new_dir = os.path.join(result.session_dir, run_dir(new_number))
            result.checks += compare_run(originals, new_dir, number, speed=speed)
    return result


def source_of(recording: Recording | CameraRecording, speed: float) -> RecordedSource | RecordedCamera:
    """What plays a recording back through its simulator: its samples, or a camera's frames (a
    simulated camera per stream)."""
    if isinstance(recording, CameraRecording):
        return RecordedCamera(recording, speed=speed)
    return RecordedSource(recording, speed=speed)


def replay_driver_options(device: str, speed: float) -> dict[str, float]:
    """Driver options of a replaying client: at ``speed`` S its device counts S times as fast as
    its recorded period (``clock_scale``), and it is silent from the prepare until the run's start
    is known and its schedule begins (up to the provisional anchor: a busy host can take seconds
    to prepare every client), which a driver that takes silence for a lost device must wait out."""
    options: dict[str, float] = {"clock_scale": speed} if speed != 1.0 else {}
    if "silence_timeout" in inspect.signature(driver_class(device).__init__).parameters:
        options["silence_timeout"] = PROVISIONAL_LEAD_S + START_IN_S
    return options


def _all_sent(lab, sources: dict[str, RecordedSource | RecordedCamera], schedule_end: float) -> bool:
    """The schedules' end (a ``time.monotonic()`` value) has passed and every simulator has gone
    through its whole schedule (sent every record, or missed some while its driver had stopped it;
    the cube's, on the virtual bus inside its client's process, is judged by the time)."""
    if time.monotonic() < schedule_end:
        return False
    return all(sim.slots_done >= n for c in lab.clients.values() for sim, n in zip(c.simulators, _lengths(sources[c.id])))


def _lengths(source: RecordedSource | RecordedCamera) -> list[int]:
    """The records each simulator of a source plays (a camera's: each stream's frames)."""
    return [len(n) for n in source.nodes] if isinstance(source, RecordedCamera) else [len(source)]


def compare_run(originals: dict[str, Recording | CameraRecording], new_dir: str, run: int, *,
                speed: float) -> list[StreamCheck]:
    """Compare a replayed run with its originals, stream by stream (a camera's: frame by frame)."""
    from importers import load

    chosen, _ = pick_files(new_dir, kind="all")
    checks = []
    for cid, orig in originals.items():
        if cid not in chosen:
            checks.append(StreamCheck(run, cid, "*", 0, 0, False, None, None, [f"{cid}: no replayed recording"]))
            continue
        if isinstance(orig, CameraRecording):
            checks += compare_frames(run, cid, orig, load_camera(chosen[cid], strict=True), speed)
            continue
        new = load(chosen[cid], strict=True)
        for name, a in orig.streams.items():
            checks.append(compare_stream(run, cid, name, a, new.streams.get(name), speed,
                                         reference_ns=device_instants(orig, name)))
    return checks


def compare_stream(run: int, cid: str, name: str, a: StreamData, b: StreamData | None, speed: float, *,
                   reference_ns: np.ndarray | None = None) -> StreamCheck:
    """Check replayed stream ``b`` against its original ``a``: counts, values, relative timing.

    Timing: each sample's time since the stream's first, the original's divided by
    ``speed``, up to one constant shift (the median difference); judged at the 99th
    percentile against ``TIMING_TOLERANCE_MS``. A problem names the instant of the
    worst sample, so that one stall of the host shows as the same instant in every stream.
    ``reference_ns`` are the original's instants by its device's clock
    (:func:`replay.recorded.device_instants`, what the replay plays), default its ``t_ns``;
    how far its ``t_ns`` lie from them is reported beside (``recorded_p99_ms``).
    """
    if b is None:
        return missing_stream(run, cid, name, len(a))
    problems = count_problems(cid, name, len(a), len(b), "samples")
    n = min(len(a), len(b))
    equal = n > 0 and np.array_equal(a.values[:n], b.values[:n], equal_nan=a.values.dtype.kind == "f")
    if n and not equal:
        bad = np.flatnonzero([not np.array_equal(x, y, equal_nan=True) for x, y in zip(a.values[:n], b.values[:n])])
        problems.append(f"{cid} {name}: values differ in {len(bad)} samples (first at sample {bad[0]})")
    rmax = rp99 = rec_p99 = None
    ref = a.t_ns if reference_ns is None else np.asarray(reference_ns)
    tmax, tp99, late = timing_check(cid, name, ref[:n], b.t_ns[:n], speed)
    if n > 1:
        rec_p99 = float(np.percentile(relative_timing_error_ms(ref, a.t_ns, 1.0), 99))
        read = relative_timing_error_ms(a.read_ns[:n], b.read_ns[:n], speed)
        rmax, rp99 = float(read.max()), float(np.percentile(read, 99))
    return StreamCheck(run, cid, name, len(a), len(b), bool(equal), tmax, tp99, problems + late, rmax, rp99, rec_p99)


# -- command line ----------------------------------------------------------------------
def register(subparsers) -> None:
    p = subparsers.add_parser(
        "replay", help="re-run a recorded session through simulated devices and real clients",
        description="Play every client file of a session (or of one run folder) back through a simulator of its "
                    "device, at the recorded timing, record it again with real clients under a coordinator, and "
                    "write a new session. --check compares the new recordings with the originals.",
    )
    p.add_argument("source", metavar="SESSION_OR_RUN", help="a session folder or one run-NNN folder")
    p.add_argument("--speed", type=float, default=1.0, help="playback speed factor (default 1)")
    p.add_argument("--out", default="replay-out", help="output folder (default ./replay-out)")
    p.add_argument("--check", action="store_true",
                   help=f"compare with the originals: identical values, relative timing of the device-clock "
                        f"times within {TIMING_TOLERANCE_MS:g} ms (99th percentile; the maximum is shown, and the "
                        f"read times' differences beside them); exit 1 on any difference")
    p.add_argument("--skip-bad", action="store_true",
                   help="skip damaged source files with a warning instead of stopping")
    p.set_defaults(func=_cmd_replay)


def _cmd_replay(args: argparse.Namespace) -> int:
    logging.basicConfig(level=logging.WARNING, format="%(levelname)s %(name)s: %(message)s")
    if args.speed <= 0:
        raise ReplayError(f"--speed must be positive, not {args.speed}")
    result = replay_session(args.source, args.out, speed=args.speed, check=args.check, skip_bad=args.skip_bad)
    for s in result.skipped:
        print(f"skipped: {s}")
    print(f"new session: {result.session_dir}")
    if args.check:
        print(format_checks(result.checks))
        for c in result.checks:
            for p in c.problems:
                print(f"DIFFERENCE: {p}")
        print("check: " + ("passed" if result.ok else "FAILED"))
        return 0 if result.ok else 1
    return 0
