"""Experiment protocols: a TOML file that says which runs a session is made of.

A protocol names its participants (pseudonymous ids), its tasks, each task's
conditions and repetitions, the devices it needs, and the instructions the
operator reads out before each run::

    [protocol]
    name = "softness-reference"
    title = "Ten presses on each reference material"
    devices = ["tekscan", "polhemus"]
    participants = ["p01"]
    duration_s = 12                 # optional: each run stops by itself after this long

    [markers]                       # the label dictionary: key -> marker label
    c = "contact"

    [[task]]
    name = "reference"
    conditions = ["soft", "medium", "hard"]
    repetitions = 1
    order = "blocked"               # or "interleaved" (repetition-major)
    instructions = "Press the {condition} reference ten times, perpendicular to its surface."
    [task.simulation]               # read only by the simulated lab (handle demo --protocol)
    world = "press"

:func:`load_protocol` reads and checks one (an unknown key, a bad name, a
missing table is refused with the file and the place); :meth:`Protocol.plan`
expands it into numbered :class:`PlanItem` runs. :func:`shipped` lists the
protocols that come with the system (``acq_server/experiments/``).
"""

from __future__ import annotations

import os
import tomllib
from dataclasses import dataclass, field, replace
from typing import Any

from acq_common.errors import ExperimentError, ProtocolError
from acq_common.experiment import check_run_meta
from acq_common.messages import check_name

SHIPPED_DIR = os.path.join(os.path.dirname(os.path.abspath(__file__)), "experiments")
ORDERS = ("blocked", "interleaved")
_PROTOCOL_KEYS = {"name", "title", "description", "devices", "participants", "duration_s"}
_TASK_KEYS = {"name", "conditions", "repetitions", "order", "instructions", "duration_s", "simulation"}


@dataclass(frozen=True)
class Task:
    """One task of a protocol: its conditions, repeated ``repetitions`` times each."""

    name: str
    conditions: tuple[str, ...]
    repetitions: int = 1
    order: str = "blocked"
    instructions: str = ""
    duration_s: float | None = None
    simulation: dict[str, Any] = field(default_factory=dict)


@dataclass(frozen=True)
class PlanItem:
    """One planned run: what it is, and what the operator is told."""

    item: int  # 1-based position in the plan
    participant: str
    task: str
    condition: str
    repetition: int
    instructions: str
    duration_s: float | None

    @property
    def name(self) -> str:
        """The run name: ``<participant>-<task>-<condition>-<repetition>``."""
        return f"{self.participant}-{self.task}-{self.condition}-{self.repetition}"

    def meta(self, protocol: str, attempt: int = 1) -> dict[str, Any]:
        """The run metadata the coordinator stores and the clients write into their files."""
        return check_run_meta({"protocol": protocol, "task": self.task, "condition": self.condition,
                               "participant": self.participant, "repetition": self.repetition,
                               "item": self.item, "attempt": attempt, "instructions": self.instructions})


@dataclass(frozen=True)
class Protocol:
    """A whole experiment protocol (see the module docstring for the file)."""

    name: str
    path: str
    title: str = ""
    description: str = ""
    devices: tuple[str, ...] = ()
    participants: tuple[str, ...] = ("p01",)
    duration_s: float | None = None
    markers: dict[str, str] = field(default_factory=dict)
    tasks: tuple[Task, ...] = ()

    def plan(self) -> list[PlanItem]:
        """Every run of the protocol, in the order the operator goes through them."""
        out: list[PlanItem] = []
        for participant in self.participants:
            for task in self.tasks:
                for rep, cond in _task_order(task):
                    text = task.instructions.format(condition=cond, repetition=rep, participant=participant,
                                                    task=task.name)
                    dur = task.duration_s if task.duration_s is not None else self.duration_s
                    out.append(PlanItem(len(out) + 1, participant, task.name, cond, rep, text, dur))
        return out

    def task(self, name: str) -> Task:
        for t in self.tasks:
            if t.name == name:
                return t
        raise ExperimentError(f"protocol {self.name} has no task {name!r}")

    def describe(self) -> dict[str, Any]:
        """What session.json keeps of the protocol (the file itself stays with the operator)."""
        return {"name": self.name, "title": self.title, "file": os.path.basename(self.path),
                "devices": list(self.devices), "participants": list(self.participants),
                "markers": dict(self.markers),
                "tasks": [{"name": t.name, "conditions": list(t.conditions), "repetitions": t.repetitions}
                          for t in self.tasks]}


def _task_order(task: Task) -> list[tuple[int, str]]:
    reps = range(1, task.repetitions + 1)
    if task.order == "blocked":
        return [(r, c) for c in task.conditions for r in reps]
    return [(r, c) for r in reps for c in task.conditions]


# -- reading ---------------------------------------------------------------------------
def shipped() -> dict[str, str]:
    """Name -> path of every protocol file that comes with the system."""
    try:
        names = sorted(f for f in os.listdir(SHIPPED_DIR) if f.endswith(".toml"))
    except FileNotFoundError:
        return {}
    return {f[:-5]: os.path.join(SHIPPED_DIR, f) for f in names}


def resolve(path_or_name: str) -> str:
    """A protocol file's path: the path itself, or the name of a shipped protocol."""
    if os.path.exists(path_or_name):
        return path_or_name
    ship = shipped()
    if path_or_name in ship:
        return ship[path_or_name]
    raise ExperimentError(f"{path_or_name}: no such protocol file (shipped protocols: {', '.join(ship) or 'none'})")


def load_protocol(path_or_name: str) -> Protocol:
    """Read and check a protocol file (or a shipped protocol by name)."""
    path = resolve(path_or_name)
    try:
        with open(path, "rb") as f:
            doc = tomllib.load(f)
    except OSError as exc:
        raise ExperimentError(f"{path}: cannot read: {exc.strerror}") from exc
    except tomllib.TOMLDecodeError as exc:
        raise ExperimentError(f"{path}: not valid TOML: {exc}") from exc
    try:
        return _parse(doc, path)
    except (ProtocolError, TypeError, ValueError, KeyError) as exc:
        raise ExperimentError(f"{path}: {exc}") from exc


def _parse(doc: dict[str, Any], path: str) -> Protocol:
    unknown = set(doc) - {"protocol", "markers", "task"}
    if unknown:
        raise ValueError(f"unknown table(s) {', '.join(sorted(unknown))}; a protocol has [protocol], [markers], [[task]]")
    head = doc.get("protocol")
    if not isinstance(head, dict):
        raise ValueError("no [protocol] table")
    _no_unknown(head, _PROTOCOL_KEYS, "[protocol]")
    tasks = doc.get("task")
    if not isinstance(tasks, list) or not tasks:
        raise ValueError("no [[task]] tables: a protocol needs at least one task")
    parsed = tuple(_parse_task(t, i) for i, t in enumerate(tasks, 1))
    if len({t.name for t in parsed}) != len(parsed):
        raise ValueError("two tasks have the same name")
    participants = tuple(check_name(p, "participant id") for p in _strings(head.get("participants", ["p01"]),
                                                                           "participants"))
    if not participants or len(set(participants)) != len(participants):
        raise ValueError("participants must be a non-empty list of distinct pseudonymous ids")
    markers = doc.get("markers", {})
    if not isinstance(markers, dict):
        raise ValueError("[markers] must be a table of key = \"label\"")
    return Protocol(
        name=check_name(head.get("name"), "protocol name"), path=os.path.abspath(path),
        title=str(head.get("title", "")), description=str(head.get("description", "")),
        devices=tuple(_strings(head.get("devices", []), "devices")), participants=participants,
        duration_s=_duration(head.get("duration_s"), "[protocol] duration_s"),
        markers={str(k): check_name(v, f"marker {k}") for k, v in markers.items()}, tasks=parsed)


def _parse_task(t: Any, i: int) -> Task:
    where = f"[[task]] #{i}"
    if not isinstance(t, dict):
        raise ValueError(f"{where} is not a table")
    _no_unknown(t, _TASK_KEYS, where)
    conditions = tuple(check_name(c, f"{where} condition") for c in _strings(t.get("conditions", []), "conditions"))
    if not conditions or len(set(conditions)) != len(conditions):
        raise ValueError(f"{where}: conditions must be a non-empty list of distinct names")
    reps = t.get("repetitions", 1)
    if not isinstance(reps, int) or isinstance(reps, bool) or not 1 <= reps <= 1000:
        raise ValueError(f"{where}: repetitions must be an integer 1..1000, not {reps!r}")
    order = t.get("order", "blocked")
    if order not in ORDERS:
        raise ValueError(f"{where}: order must be one of {', '.join(ORDERS)}, not {order!r}")
    sim = t.get("simulation", {})
    if not isinstance(sim, dict):
        raise ValueError(f"{where}: simulation must be a table")
    instructions = str(t.get("instructions", ""))
    try:
        instructions.format(condition="", repetition=0, participant="", task="")
    except (KeyError, IndexError, ValueError) as exc:
        raise ValueError(f"{where}: instructions may use {{condition}} {{repetition}} {{participant}} {{task}} "
                         f"only ({exc})") from exc
    return Task(name=check_name(t.get("name"), f"{where} name"), conditions=conditions, repetitions=reps,
                order=order, instructions=instructions, duration_s=_duration(t.get("duration_s"), f"{where} duration_s"),
                simulation=dict(sim))


def _no_unknown(table: dict[str, Any], known: set[str], where: str) -> None:
    unknown = set(table) - known
    if unknown:
        raise ValueError(f"{where}: unknown key(s) {', '.join(sorted(unknown))}; known: {', '.join(sorted(known))}")


def _strings(value: Any, what: str) -> list[str]:
    if not isinstance(value, list) or not all(isinstance(v, str) for v in value):
        raise ValueError(f"{what} must be a list of strings")
    return value


def _duration(value: Any, what: str) -> float | None:
    if value is None:
        return None
    if isinstance(value, bool) or not isinstance(value, (int, float)) or not 0 < value <= 3600:
        raise ValueError(f"{what} must be a number of seconds in (0, 3600], not {value!r}")
    return float(value)


def format_plan(protocol: Protocol) -> str:
    """The plan as the operator reads it: one line per run, then the totals."""
    plan = protocol.plan()
    lines = [f"protocol {protocol.name}" + (f": {protocol.title}" if protocol.title else ""),
             f"  devices: {', '.join(protocol.devices) or 'any'}; participants: {', '.join(protocol.participants)}"]
    if protocol.markers:
        lines.append("  markers: " + ", ".join(f"{k} = {v}" for k, v in protocol.markers.items()))
    for p in plan:
        dur = f"{p.duration_s:g} s" if p.duration_s else "until stopped"
        lines.append(f"  {p.item:>3}  {p.name:<32} {dur:<14} {p.instructions}")
    total = sum(p.duration_s or 0 for p in plan)
    lines.append(f"{len(plan)} runs" + (f", {total:g} s of recording" if total else ""))
    return "\n".join(lines)


def with_duration(protocol: Protocol, seconds: float) -> Protocol:
    """The same protocol with every run lasting ``seconds`` (a shorter simulated session)."""
    return replace(protocol, duration_s=float(seconds),
                   tasks=tuple(replace(t, duration_s=float(seconds)) for t in protocol.tasks))
