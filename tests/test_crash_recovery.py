"""A client killed mid-recording: SIGKILL a real ``handle synth --realtime``
process and check that its file imports (non-strict) every sample older than
one second before the kill — the writers' flush guarantee — in both formats.

The test synchronises on the process's status lines (printed after the
samples they count were handed to the writer), never on blind sleeps.
"""

from __future__ import annotations

import math
import os
import queue
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path

import numpy as np
import pytest

import importers
from acq_common.errors import CorruptRecordingError
from formats.catalog import stream

FLUSH_GUARANTEE_S = 1.0
SCHED_LAG_S = 0.05
REPO = Path(__file__).resolve().parent.parent


class Recorder:
    """``handle synth --realtime`` in a subprocess, with its stdout lines in a queue."""

    def __init__(self, device: str, out: Path, seconds: float = 120.0) -> None:
        self.proc = subprocess.Popen(
            [sys.executable, "-m", "acq_console.main", "synth", device, "--seconds", str(seconds),
             "--out", str(out), "--realtime"],
            cwd=REPO, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
        self.lines: queue.Queue[str | None] = queue.Queue()
        self.status: list[tuple[int, float, int]] = []  # (received wall ns, elapsed s, samples written)
        threading.Thread(target=self._pump, daemon=True).start()

    def _pump(self) -> None:
        for line in self.proc.stdout:
            self.lines.put(line)
        self.lines.put(None)

    def wait_elapsed(self, seconds: float, timeout: float = 60.0) -> float:
        """Block until a status line reports at least ``seconds`` of recording."""
        deadline = time.monotonic() + timeout
        while True:
            line = self.lines.get(timeout=max(0.01, deadline - time.monotonic()))
            if line is None:
                raise AssertionError(f"recorder exited early: {self.proc.wait()} {self.proc.stderr.read()}")
            parts = line.split()
            if len(parts) == 4 and parts[1] == "s":
                self.status.append((time.time_ns(), float(parts[0]), int(parts[2])))
                if float(parts[0]) >= seconds:
                    return float(parts[0])

    def written_before(self, t_ns: int) -> int:
        """Samples the process had reported written before wall time ``t_ns``."""
        return max((n for recv, _, n in self.status if recv < t_ns), default=0)

    def kill(self) -> int:
        t = time.time_ns()
        self.proc.send_signal(signal.SIGKILL)
        self.proc.wait(timeout=30)
        return t

    def stop(self) -> None:
        if self.proc.poll() is None:
            self.proc.kill()
        self.proc.wait(timeout=30)
        for f in (self.proc.stdout, self.proc.stderr):
            f.close()


@pytest.fixture
def recorder():
    started: list[Recorder] = []

    def start(device: str, out: Path, **kw) -> Recorder:
        r = Recorder(device, out, **kw)
        started.append(r)
        return r

    yield start
    for r in started:
        r.stop()


@pytest.mark.parametrize("fmt", ["xml", "mcap"])
@pytest.mark.parametrize("device", ["tekscan", "polhemus"])
def test_sigkill_keeps_everything_older_than_a_second(tmp_path, recorder, device, fmt):
    out = tmp_path / f"{device}.{fmt}"
    rec = recorder(device, out)
    rec.wait_elapsed(3.0)
    killed_ns = rec.kill()
    assert rec.proc.returncode == -signal.SIGKILL

    with pytest.raises(CorruptRecordingError, match=str(out)):
        importers.load(out)
    got = importers.load(out, strict=False)
    assert got.footer is None and got.problems
    assert got.device == device
    # the guarantee itself: whatever was handed to the writer over a second before the kill is on disk
    assert sum(len(s) for s in got.streams.values()) >= rec.written_before(killed_ns - int(FLUSH_GUARANTEE_S * 1e9))
    for name, s in got.streams.items():
        rate = stream(name).rate_hz
        assert len(s) > 0, name
        np.testing.assert_array_equal(s.seq, np.arange(len(s)))  # nothing missing before the cut
        start = int(s.t_ns[0])
        np.testing.assert_array_equal(s.t_ns, start + np.rint(s.seq * (1e9 / rate)).astype(np.int64))
        # every sample stamped more than the flush interval before the kill is there (allowing
        # SCHED_LAG_S for the recorder running late on a busy machine)
        older = math.floor((killed_ns - (FLUSH_GUARANTEE_S + SCHED_LAG_S) * 1e9 - start) * rate / 1e9) + 1
        assert len(s) >= older, (name, len(s), older)
        assert int(s.t_ns[-1]) <= killed_ns
        lo, hi = stream(name).value_range
        assert np.nanmin(s.values) >= lo and np.nanmax(s.values) <= hi


@pytest.mark.parametrize("fmt", ["xml", "mcap"])
def test_sigterm_closes_the_file_cleanly(tmp_path, recorder, fmt):
    out = tmp_path / f"glove.{fmt}"
    rec = recorder("cyberglove", out)
    rec.wait_elapsed(1.0)
    rec.proc.send_signal(signal.SIGTERM)
    assert rec.proc.wait(timeout=30) == 130
    got = importers.load(out)  # strict: the file is complete
    assert got.footer is not None and got.footer.closed == "aborted" and got.footer.reason == "interrupted"
    s = got.streams["cyberglove/joints"]
    assert len(s) >= 100 and got.footer.streams["cyberglove/joints"].count == len(s)
    assert os.path.getsize(out) > 0
