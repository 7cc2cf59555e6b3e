"""One device simulator in a process of its own, driven by the local lab over pipes.

A real lab's devices never wait for each other or for the computer. Simulators
sharing one Python process do: one interpreter lock, and the coordinator's work
on top. At high replay speeds that delayed records by tens of milliseconds, so
the local lab gives every simulator a process (:class:`SimProcess`).

The child (``python -m replay.sim_host DEVICE``; the name is there for ``ps``) reads from standard input an 8-byte
little-endian length and a pickle of ``{"device": ..., "options": ...}`` (the
keyword arguments of :func:`replay.simulators.open_simulator`, source and
schedule included), opens and starts the simulator, and answers on standard
output with one JSON line ``{"driver_config": {...}}`` (or ``{"error": ...}``).
Then it takes text lines:

- ``anchor <monotonic seconds>``: the schedule anchor (see :mod:`acq_wire.streaming`);
- ``sent``: answered with ``{"sent": <records sent>}``;
- ``control <JSON>``: passed to the signal source's ``control(msg)`` (a world that
  follows an experiment protocol switches to the next run's condition), answered
  with ``{"control": true}`` or ``{"error": ...}``.

A source with ``open()`` / ``close()`` (a simulated world steered over the
network) is opened before the simulator starts and closed after it stops.

It stops on end of input (the lab closed the pipe, or is gone), SIGTERM or SIGINT.
"""

from __future__ import annotations

import json
import os
import pickle
import select
import signal
import subprocess
import sys
import time
from typing import Any, BinaryIO

from acq_common.errors import SimHostError

START_TIMEOUT_S = 60.0  # imports, a pty, maybe a large recording to unpickle
REPLY_TIMEOUT_S = 10.0


class SimProcess:
    """A simulator in a child process, with the part of the simulator interface the lab uses:
    ``driver_config``, ``set_anchor()``, ``records_sent``, ``slots_done`` and ``stop()``."""

    def __init__(self, device: str, options: dict[str, Any], *, log_path: str, env: dict[str, str] | None = None) -> None:
        self.device = device
        self.log_path = log_path
        self._pending = b""
        with open(log_path, "ab") as logf:
            self.process = subprocess.Popen([sys.executable, "-m", "replay.sim_host", device], stdin=subprocess.PIPE,
                                            stdout=subprocess.PIPE, stderr=logf, env=env)
        assert self.process.stdin is not None and self.process.stdout is not None  # both are pipes
        self._stdin, self._stdout = self.process.stdin, self.process.stdout
        try:
            try:
                blob = pickle.dumps({"device": device, "options": options}, protocol=pickle.HIGHEST_PROTOCOL)
            except (pickle.PicklingError, TypeError, AttributeError) as exc:
                raise SimHostError(f"{device} simulator: its options (source, schedule) cannot be sent to "
                                   f"its process: {exc}") from exc
            self._stdin.write(len(blob).to_bytes(8, "little") + blob)
            self._stdin.flush()
            self.driver_config: dict[str, Any] = self._reply("driver_config", START_TIMEOUT_S)
        except BaseException:
            self.stop()
            raise

    def set_anchor(self, anchor: float) -> None:
        """Make the simulator count its schedule from ``anchor`` (a ``time.monotonic()`` value)."""
        self._send(f"anchor {anchor!r}")

    def control(self, msg: dict[str, Any]) -> None:
        """Pass ``msg`` to the simulator's signal source (``source.control(msg)``); waits for the answer."""
        self._send("control " + json.dumps(msg))
        self._reply("control", REPLY_TIMEOUT_S)

    def inject(self, data: bytes) -> None:
        """Send ``data`` raw on the simulated link before the next record (the simulator's ``inject``)."""
        self._send("inject " + data.hex())
        self._reply("inject", REPLY_TIMEOUT_S)

    @property
    def records_sent(self) -> int:
        self._send("sent")
        return int(self._reply("sent", REPLY_TIMEOUT_S))

    @property
    def slots_done(self) -> int:
        """Slots of its schedule behind it (sent, or missed while its stream was stopped)."""
        self._send("done")
        return int(self._reply("done", REPLY_TIMEOUT_S))

    def _send(self, line: str) -> None:
        try:
            self._stdin.write((line + "\n").encode("ascii"))
            self._stdin.flush()
        except (BrokenPipeError, ValueError) as exc:
            raise SimHostError(f"{self.device} simulator process is gone{self._log_tail()}") from exc

    def _reply(self, key: str, timeout: float) -> Any:
        deadline = time.monotonic() + timeout
        while True:
            line = self._line(deadline, key)
            msg = json.loads(line)
            if "error" in msg:
                raise SimHostError(f"{self.device} simulator: {msg['error']}")
            if key in msg:
                return msg[key]

    def _line(self, deadline: float, key: str) -> bytes:
        fd = self._stdout.fileno()
        while b"\n" not in self._pending:
            left = deadline - time.monotonic()
            if left <= 0 or not select.select([fd], [], [], left)[0]:
                raise SimHostError(f"{self.device} simulator process: no {key!r} answer in time{self._log_tail()}")
            data = os.read(fd, 65536)
            if not data:
                self.process.wait(timeout=5)
                raise SimHostError(f"{self.device} simulator process exited with {self.process.returncode}"
                                   f"{self._log_tail()}")
            self._pending += data
        line, _, self._pending = self._pending.partition(b"\n")
        return line

    def _log_tail(self) -> str:
        try:
            with open(self.log_path, errors="replace") as f:
                tail = f.read().strip().splitlines()[-3:]
        except OSError:
            return ""
        return f" (log {self.log_path}: {' | '.join(tail)})" if tail else ""

    def stop(self) -> None:
        """End the process (closing its input asks it to stop; it is killed if it does not)."""
        proc = self.process
        try:
            self._stdin.close()
        except OSError:
            pass
        try:
            proc.wait(timeout=10)
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.wait()
        self._stdout.close()


# -- the child ------------------------------------------------------------------------
def _read_spec(stdin: BinaryIO) -> dict[str, Any]:
    size = int.from_bytes(stdin.read(8), "little")
    blob = stdin.read(size)
    if len(blob) != size:
        raise SimHostError("the simulator's description was cut short")
    return pickle.loads(blob)


def _answer(stdout: BinaryIO, msg: dict[str, Any]) -> None:
    stdout.write((json.dumps(msg) + "\n").encode("ascii"))
    stdout.flush()


def _control(source: Any, text: str) -> dict[str, Any]:
    if not hasattr(source, "control"):
        return {"error": "this simulator's signal source takes no control messages"}
    try:
        source.control(json.loads(text))
    except Exception as exc:  # the lab gets the reason; the simulator goes on
        return {"error": f"control: {type(exc).__name__}: {exc}"}
    return {"control": True}


def main() -> int:
    from .simulators import open_simulator

    stdin, stdout = sys.stdin.buffer, sys.stdout.buffer
    sys.stdout = sys.stderr  # standard output carries the answers only
    signal.signal(signal.SIGTERM, lambda *_: sys.exit(0))
    signal.signal(signal.SIGINT, lambda *_: sys.exit(0))
    source = None
    try:
        spec = _read_spec(stdin)
        source = spec["options"].get("source")
        if hasattr(source, "open"):
            source.open()
        sim = open_simulator(spec["device"], **spec["options"])
    except Exception as exc:
        _answer(stdout, {"error": f"{type(exc).__name__}: {exc}"})
        _close(source)
        return 1
    sim.start()
    try:
        _answer(stdout, {"driver_config": sim.driver_config})
        for raw in stdin:
            word, _, value = raw.decode("ascii", "replace").strip().partition(" ")
            if word == "anchor":
                sim.anchor = float(value)
            elif word == "sent":
                _answer(stdout, {"sent": sim.records_sent})
            elif word == "done":
                _answer(stdout, {"done": sim.slots_done})
            elif word == "control":
                _answer(stdout, _control(spec["options"].get("source"), value))
            elif word == "inject":
                _answer(stdout, _inject(sim, value))
    except BrokenPipeError:
        pass  # the lab is gone
    finally:
        sim.stop()
        _close(source)
    return 0


def _inject(sim: Any, hexdata: str) -> dict[str, Any]:
    if not hasattr(sim, "inject"):
        return {"error": "this simulator takes no injected bytes"}
    try:
        sim.inject(bytes.fromhex(hexdata))
    except ValueError as exc:
        return {"error": f"inject: {exc}"}
    return {"inject": True}


def _close(source: Any) -> None:
    if hasattr(source, "close"):
        source.close()


if __name__ == "__main__":
    os.environ.setdefault("PYTHONUNBUFFERED", "1")
    sys.exit(main())
