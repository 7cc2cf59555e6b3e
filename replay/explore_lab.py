"""The simulated lab of ``handle demo --scenario explore``: the live exploration loop end to end.

The local lab (:mod:`replay.lab`) runs the Tekscan and Liberty simulators and
their clients; the simulators are driven by a touch world
(:mod:`acq_synthetic.touch_world`) that presses wherever the live exploration's
latest target says (:class:`ZenohTargets`, subscribed inside each
simulator's process). For each run a real ``handle explore live`` process
finds the presses on the clients' live samples, updates its grid and
publishes the next target; the world's next press goes there. The lab
records the runs as usual; afterwards the presses are found again in the
recorded files and held against the targets (:func:`acq_models.exploration.demo.exploration_report`).
"""

from __future__ import annotations

import json
import os
import re
import subprocess
import sys
import threading
import time
from dataclasses import dataclass, field
from typing import Any, TextIO

from acq_common.errors import LabError
from acq_common.messages import DEFAULT_PREFIX, Keys
from acq_common.zenoh_config import ZenohSettings
from acq_models.exploration.demo import complete_presses, exploration_report, touch_model
from acq_models.softness import pair_recordings
from acq_synthetic.exploration_world import Layout
from acq_synthetic.touch_world import touch_layout
from acq_synthetic.worlds import describe_scenario, scenario_sources
from importers import load_session

from .lab import LocalLab, free_tcp_port, repo_pythonpath

EXPLORE_DEVICES = ("tekscan", "polhemus")
LISTENING = "exploring for the borders of"
EXPLORER_START_S = 60.0
MAX_TARGET_BYTES = 64 * 1024
# the last line of handle explore live
TALLY = re.compile(r"^(?P<presses>\d+) presses explored, (?P<skipped>\d+) skipped, (?P<short>\d+) contact")


class ZenohTargets:
    """The targets of ``<prefix>/explore/target`` as ``received() -> [(press_end_ns, x_cm, y_cm), ...]``.

    Pickled into a simulator's process with its endpoint only; :meth:`open`
    (called there before the simulator starts) opens the session.
    """

    def __init__(self, endpoint: str, prefix: str = DEFAULT_PREFIX) -> None:
        self.endpoint = endpoint
        self.prefix = prefix
        self._got: list[tuple[int, float, float]] = []
        self._lock = threading.Lock()
        self._session: Any = None
        self._sub: Any = None

    def __getstate__(self) -> dict[str, str]:
        return {"endpoint": self.endpoint, "prefix": self.prefix}

    def __setstate__(self, state: dict[str, str]) -> None:
        ZenohTargets.__init__(self, state["endpoint"], state["prefix"])

    def open(self) -> None:
        import zenoh

        conf = ZenohSettings(connect=[self.endpoint], prefix=self.prefix).client_config()
        self._session = zenoh.open(conf)
        self._sub = self._session.declare_subscriber(Keys(self.prefix).explore("target"), self._on_target)

    def _on_target(self, sample) -> None:
        payload = bytes(sample.payload.to_bytes())
        try:
            if len(payload) > MAX_TARGET_BYTES:
                raise ValueError(f"{len(payload)} bytes")
            msg = json.loads(payload)
            entry = (int(msg["press_end_ns"]), float(msg["next_x_cm"]), float(msg["next_y_cm"]))
        except (ValueError, KeyError, TypeError) as exc:
            print(f"explore target not usable: {exc}", file=sys.stderr)
            return
        with self._lock:
            self._got.append(entry)

    def received(self) -> list[tuple[int, float, float]]:
        with self._lock:
            return list(self._got)

    def close(self) -> None:
        if self._session is not None:
            self._sub.undeclare()
            self._session.close()
            self._session = None


class TargetWatch:
    """The demo's own view of the exploration: every target with its arrival time, and the last grid."""

    def __init__(self, endpoint: str) -> None:
        self.endpoint = endpoint
        self.keys = Keys()
        self._lock = threading.Lock()
        self.targets: list[dict] = []
        self.arrivals_ns: list[int] = []
        self.grid: dict | None = None

    def __enter__(self) -> "TargetWatch":
        import zenoh

        self._session = zenoh.open(ZenohSettings(connect=[self.endpoint]).client_config())
        self._subs = [self._session.declare_subscriber(self.keys.explore("target"), self._on_target),
                      self._session.declare_subscriber(self.keys.explore("grid"), self._on_grid)]
        return self

    def __exit__(self, *exc) -> None:
        for s in self._subs:
            s.undeclare()
        self._session.close()

    def _on_target(self, sample) -> None:
        now = time.time_ns()  # the clock the clients stamp their samples with (one host)
        msg = _message(sample, ("press_cell", "next_cell", "press_end_ns"))
        if msg is not None:
            with self._lock:
                self.targets.append(msg)
                self.arrivals_ns.append(now)

    def _on_grid(self, sample) -> None:
        msg = _message(sample, ("materials", "map", "presses"))
        if msg is not None:
            with self._lock:
                self.grid = msg

    def take(self) -> tuple[list[dict], list[int], dict | None]:
        """What arrived since the last take."""
        with self._lock:
            out = (self.targets, self.arrivals_ns, self.grid)
            self.targets, self.arrivals_ns, self.grid = [], [], None
        return out


def _message(sample, keys: tuple[str, ...]) -> dict | None:
    """A JSON object with ``keys`` from a sample, or None (said on stderr): nothing malformed gets into a report."""
    payload = bytes(sample.payload.to_bytes())
    try:
        msg = json.loads(payload) if len(payload) <= MAX_TARGET_BYTES * 16 else None
    except ValueError:
        msg = None
    if not isinstance(msg, dict) or any(k not in msg for k in keys):
        print(f"{sample.key_expr}: message not usable ({len(payload)} bytes)", file=sys.stderr)
        return None
    return msg


class ExplorerProcess:
    """``handle explore live`` as a child process; it stops when its standard input closes."""

    def __init__(self, argv: list[str], log_path: str, env: dict[str, str]) -> None:
        self.log_path = log_path
        self.listening = threading.Event()
        self.tally: dict[str, int] = {}
        self._log = open(log_path, "w", encoding="utf-8")
        self.process = subprocess.Popen([sys.executable, "-m", "acq_console.main", *argv], stdin=subprocess.PIPE,
                                        stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True, env=env)
        self._reader = threading.Thread(target=self._read, name="explorer-log", daemon=True)
        self._reader.start()

    def _read(self) -> None:
        assert self.process.stdout is not None  # started with stdout a pipe
        for line in self.process.stdout:
            self._log.write(line)
            self._log.flush()
            if line.startswith(LISTENING):
                self.listening.set()
            found = TALLY.search(line)
            if found:
                self.tally = {k: int(v) for k, v in found.groupdict().items()}

    def wait_listening(self, timeout: float) -> None:
        deadline = time.monotonic() + timeout
        while not self.listening.wait(0.1):
            if self.process.poll() is not None or time.monotonic() > deadline:
                self.stop()
                tail = " | ".join(open(self.log_path, encoding="utf-8").read().strip().splitlines()[-3:])
                raise LabError(f"handle explore live did not start listening ({tail or 'no output'}; log {self.log_path})")

    def stop(self) -> int:
        if self.process.stdin is not None and not self.process.stdin.closed:
            self.process.stdin.close()
        try:
            code = self.process.wait(timeout=15)
        except subprocess.TimeoutExpired:
            self.process.kill()
            code = self.process.wait()
        self._reader.join(5)
        self._log.close()
        return code


@dataclass
class ExploreOutcome:
    """What the explore demo recorded and found: the session, one report per run."""

    session_dir: str
    interrupted: bool = False
    reports: dict[int, dict] = field(default_factory=dict)
    problems: list[str] = field(default_factory=list)


def explorer_argv(endpoint: str, model_path: str, layout: Layout, task_material: str) -> list[str]:
    """``handle explore live`` over the layout's board, for ``task_material``."""
    ny, nx = layout.shape
    c = layout.cell_cm
    return ["explore", "live", "--connect", endpoint, "--model", model_path, "--material", task_material,
            "--extent", "0", repr((nx - 0.5) * c), "0", repr((ny - 0.5) * c), "--cell-cm", repr(c), "--exit-with-stdin"]


def explore_in_lab(out_dir: str, *, seconds: float, runs: int = 1, seed: int = 0, devices: tuple[str, ...] = EXPLORE_DEVICES,
                   out: TextIO = sys.stdout, stop: threading.Event | None = None, on_tick=None,
                   layout: Layout | None = None) -> ExploreOutcome:
    """Record ``runs`` explorations of ``seconds`` each through the simulated lab; report each."""
    missing = [d for d in EXPLORE_DEVICES if d not in devices]
    if missing:
        raise LabError(f"scenario explore needs {' and '.join(EXPLORE_DEVICES)}; {', '.join(missing)} not among the devices")
    stop = stop or threading.Event()
    layout = layout or touch_layout()
    task = next(iter(layout.tasks.values()))
    os.makedirs(out_dir, exist_ok=True)
    model_path = os.path.join(os.path.abspath(out_dir), "touch-softness-model.json")
    touch_model(layout, seed=seed).save(model_path)
    out.write(f"  scenario explore: {describe_scenario('explore')}\n"
              f"  softness model of {' and '.join(layout.materials)} trained on simulated presses: {model_path}\n")
    endpoint = f"tcp/127.0.0.1:{free_tcp_port()}"
    sources = scenario_sources("explore", seed=seed, layout=layout, targets=ZenohTargets(endpoint))
    outcome = ExploreOutcome("")
    seen: dict[int, tuple[list[dict], list[int], dict | None, dict[str, int]]] = {}
    with LocalLab(out_dir, devices=EXPLORE_DEVICES, sources=sources, endpoint=endpoint) as lab:
        out.write(f"  coordinator on {lab.endpoint}; clients connected: {', '.join(lab.clients)}\n")
        env = {**os.environ, "PYTHONPATH": repo_pythonpath(), "PYTHONUNBUFFERED": "1"}
        with TargetWatch(endpoint) as watch:
            for k in range(runs):
                number, interrupted, tally = _one_run(lab, watch, k + 1, seconds,
                                                      explorer_argv(endpoint, model_path, layout, task), env, out, stop, on_tick)
                seen[number] = (*watch.take(), tally)
                if interrupted or stop.is_set():
                    outcome.interrupted = True
                    break
        out.write("  collecting files ...\n")
        lab.collect()
        outcome.session_dir = lab.session_dir
    recorded = recorded_presses(outcome.session_dir, outcome.problems)
    for number, (targets, arrivals, grid, tally) in seen.items():
        outcome.reports[number] = exploration_report(layout, task, targets, grid, recorded.get(number, []), arrivals)
        outcome.reports[number]["explorer"] = tally
    with open(os.path.join(outcome.session_dir, "exploration.json"), "w", encoding="utf-8") as f:
        json.dump({str(k): v for k, v in outcome.reports.items()}, f, indent=1)
        f.write("\n")
    return outcome


def _one_run(lab: LocalLab, watch: TargetWatch, k: int, seconds: float, argv: list[str], env: dict[str, str],
             out: TextIO, stop: threading.Event, on_tick) -> tuple[int, bool, dict[str, int]]:
    """One exploration: a fresh ``handle explore live``, one recorded run; (run number, interrupted, its tally)."""
    explorer = ExplorerProcess(argv, os.path.join(lab.logs_dir, f"explore-{k}.log"), env)
    interrupted, number = False, k
    try:
        explorer.wait_listening(EXPLORER_START_S)
        watch.take()  # nothing before this run's exploration counts
        try:
            number = lab.record(seconds, name=f"explore-{k}", on_tick=on_tick, stop=stop)["start"]["run"]
        except KeyboardInterrupt:
            interrupted = True
            out.write("\n  interrupted: stopping the run and keeping what was recorded\n")
            lab.coord.run_stop(at_s=0.0)
        if out.isatty():
            out.write("\n")
    finally:
        code = explorer.stop()
    if code != 0:
        out.write(f"  handle explore live ended with exit code {code} (log {explorer.log_path})\n")
    return number, interrupted, explorer.tally


def recorded_presses(session_dir: str, problems: list[str]) -> dict[int, list]:
    """Per run number: the presses wholly inside its Tekscan + Liberty recordings (what cannot be read goes to ``problems``)."""
    session = load_session(session_dir, strict=False)
    problems.extend(session.problems)
    found: dict[int, list] = {}
    for run in session:
        recs = {rec.device: rec for rec in run.clients.values()}
        try:
            series = pair_recordings(recs["tekscan"], recs["polhemus"])
            found[run.number] = complete_presses(series)
        except Exception as exc:  # a run without usable presses is reported, the others still are
            problems.append(f"run {run.number}: no presses found in the recording: {exc}")
            found[run.number] = []
    return found

