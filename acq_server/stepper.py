"""Stepping through an experiment protocol, one confirmed run at a time.

:func:`step_through` is ``handle session run``: for every planned run it shows
the instructions and waits for the operator (Enter starts it, ``s`` skips it
with a reason, ``q`` ends the session), starts the run with its metadata, stops
it after the protocol's duration (or when the operator presses Enter), and
asks for a verdict: keep it, redo it (``r``, with a reason: the planned run is
recorded again as its next attempt) or discard it (``x``, with a reason). The
operator's answers go to the coordinator's manifest (``experiment`` command).

The coordinator is reached through an *operator*: anything with
``status()``, ``run_start(name=, at_s=, meta=)``, ``run_stop(at_s=)`` and
``experiment(msg)`` -- the in-process :class:`acq_server.coordinator.Coordinator`
itself, or the command-line's remote one.
"""

from __future__ import annotations

import threading
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any, TextIO
from typing import Protocol as Interface

from .experiment import ExperimentError, PlanItem, Protocol


class Operator(Interface):
    def status(self) -> dict[str, Any]: ...
    def run_start(self, name: str = "", at_s: float = 0.5, clients: list[str] | None = None,
                  meta: dict[str, Any] | None = None) -> dict[str, Any]: ...
    def run_stop(self, at_s: float = 0.5) -> dict[str, Any]: ...
    def experiment(self, msg: dict[str, Any]) -> dict[str, Any]: ...
    def note(self, text: str, kind: str = "note") -> dict[str, Any]: ...


@dataclass
class StepResult:
    """What happened to the plan: runs kept, redone, discarded; items skipped; whether it was finished."""

    kept: list[int] = field(default_factory=list)  # run numbers
    redone: list[int] = field(default_factory=list)
    discarded: list[int] = field(default_factory=list)
    skipped: list[int] = field(default_factory=list)  # plan items
    failed: list[int] = field(default_factory=list)  # runs where a client failed
    quit: bool = False


def check_devices(protocol: Protocol, status: dict[str, Any]) -> None:
    """Refuse to start when a device the protocol needs has no connected client."""
    alive = {(c.get("device") or (c.get("status") or {}).get("device")) for c in status["clients"].values()
             if c.get("alive", True) and c.get("state") != "lost"}
    missing = [d for d in protocol.devices if d not in alive]
    if missing:
        raise ExperimentError(f"protocol {protocol.name} needs {', '.join(missing)}, which no connected client "
                              f"records (connected: {', '.join(sorted(a for a in alive if a)) or 'none'})")


def step_through(protocol: Protocol, op: Operator, *, ask: Callable[[str], str], out: TextIO,
                 auto: bool = False, at_s: float = 0.5, start_item: int = 1,
                 before_run: Callable[[PlanItem], None] | None = None,
                 stop: threading.Event | None = None) -> StepResult:
    """Go through ``protocol``'s plan with the operator (``auto``: start and keep every run unasked)."""
    plan = [p for p in protocol.plan() if p.item >= start_item]
    check_devices(protocol, op.status())
    op.experiment({"action": "protocol", "protocol": protocol.describe()})
    stop = stop or threading.Event()
    result = StepResult()
    for item in plan:
        if not _one_item(protocol, item, len(protocol.plan()), op, ask, out, auto, at_s, before_run, stop, result):
            result.quit = True
            break
    out.write(f"session: {len(result.kept)} run(s) kept, {len(result.redone)} redone, {len(result.discarded)} "
              f"discarded, {len(result.skipped)} planned run(s) skipped" + (" (ended early)" if result.quit else "") + "\n")
    return result


def _one_item(protocol, item, total, op, ask, out, auto, at_s, before_run, stop, result) -> bool:
    """Record one planned run until it is kept, discarded or skipped; False when the operator quits."""
    attempt = 1
    while True:
        dur = f"{item.duration_s:g} s" if item.duration_s else "until you press Enter"
        out.write(f"[{item.item}/{total}] {item.name} (attempt {attempt}, {dur}): {item.instructions}\n")
        answer = "" if auto else ask("  Enter: start, s: skip, q: quit > ").strip().lower()
        if answer == "q":
            return False
        if answer == "s":
            reason = _reason(ask, "  why is it skipped? > ")
            op.experiment({"action": "skip", "item": item.item, "name": item.name,
                           "meta": item.meta(protocol.name, attempt), "reason": reason})
            result.skipped.append(item.item)
            out.write(f"  skipped: {reason}\n")
            return True
        if before_run is not None:
            before_run(item)
        number, ok = _record(item, attempt, protocol, op, ask, out, at_s, stop)
        if not ok:
            result.failed.append(number)
        if stop.is_set():
            op.experiment({"action": "outcome", "run": number, "outcome": "interrupted", "reason": "stopped"})
            return False
        verdict = "" if auto else ask("  Enter: keep, r: redo, x: discard > ").strip().lower()
        if verdict in ("r", "x"):
            reason = _reason(ask, "  why? > ")
            outcome = "redo" if verdict == "r" else "discarded"
            op.experiment({"action": "outcome", "run": number, "outcome": outcome, "reason": reason})
            (result.redone if outcome == "redo" else result.discarded).append(number)
            out.write(f"  run {number} {'to be redone' if outcome == 'redo' else 'discarded'}: {reason}\n")
            if outcome == "redo":
                attempt += 1
                continue
            return True
        op.experiment({"action": "outcome", "run": number, "outcome": "kept"})
        result.kept.append(number)
        return True


def _record(item: PlanItem, attempt: int, protocol: Protocol, op: Operator, ask, out: TextIO, at_s: float,
            stop: threading.Event) -> tuple[int, bool]:
    started = op.run_start(name=item.name, at_s=at_s, meta=item.meta(protocol.name, attempt))
    number = started["run"]
    bad = {c: r.get("error") for c, r in started["clients"].items() if not r.get("ok")}
    out.write(f"  run {number} {started['state']}" + (f"; not started: {bad}" if bad else "") + "\n")
    if item.duration_s:
        t_end = time.monotonic() + at_s + item.duration_s - 0.3
        while not stop.is_set() and time.monotonic() < t_end:
            stop.wait(min(0.5, t_end - time.monotonic()))
        stop_in = 0.0 if stop.is_set() else max(0.0, t_end + 0.3 - time.monotonic())
    else:
        _while_recording(protocol, op, ask, out)
        stop_in = at_s
    stopped = op.run_stop(at_s=stop_in)
    errors = {c: r.get("error") or r.get("reason") for c, r in stopped["clients"].items()
              if r.get("error") or r.get("closed") not in ("clean", None)}
    counts = sum(sum(v.get("count", 0) for v in (r.get("counts") or {}).values()) for r in stopped["clients"].values())
    out.write(f"  run {number} stopped: {counts} samples" + (f"; problems: {errors}" if errors else "") + "\n")
    return number, not bad and not errors


def _while_recording(protocol: Protocol, op: Operator, ask, out: TextIO) -> None:
    """Until the operator presses Enter: a marker key of the protocol's dictionary marks, ``n TEXT`` notes."""
    keys = ", ".join(f"{k}: {v}" for k, v in protocol.markers.items())
    prompt = "  recording; Enter: stop, n TEXT: note" + (f", markers {keys}" if keys else "") + " > "
    while True:
        line = ask(prompt).strip()
        if not line or line == "q":
            return
        if line in protocol.markers:
            res = op.note(protocol.markers[line], kind="marker")
            out.write(f"  marker {protocol.markers[line]} at {res['t_ns']}\n")
        elif line.startswith("n "):
            res = op.note(line[2:].strip())
            out.write(f"  note at {res['t_ns']}\n")
        else:
            out.write(f"  {line!r} is no marker key of this protocol ({keys or 'it has none'}); Enter stops the run\n")


def _reason(ask: Callable[[str], str], prompt: str) -> str:
    for _ in range(3):
        text = ask(prompt).strip()
        if text:
            return text
    raise ExperimentError("a reason is required (none was given)")
