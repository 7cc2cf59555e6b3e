"""Many simulated glove clients in one process, for benchmarks of labs larger than the machine.

A benchmark starts a few such worker processes (``python -m bench.X --worker ...``), each
running a share of the clients, instead of one process per client. Their simulated gloves
run in the same process (:func:`serve_glove_clients`) or in processes of their own
(:func:`serve_gloves`, the ports handed over in a file): a device's timing does not depend
on its client, and simulators that share a process with busy clients wait for its
interpreter lock.
"""

from __future__ import annotations

import json
import os
import sys
import threading
from typing import TYPE_CHECKING, Any

import numpy as np

from acq_clients.client import AcqClient
from acq_clients.client_options import ClientOptions
from acq_clients.devices import driver_class
from acq_common.priority import starting_at_priority
from acq_common.zenoh_config import ZenohSettings
from acq_wire.streaming import SimulatorGroup
from formats.catalog import stream

from .simulators import open_simulator

if TYPE_CHECKING:
    from .sim_cyberglove import CyberGloveSimulator


class StillHand:
    """A glove source whose hand does not move: the same values at every instant.

    A simulated device computes its values in the client's own process; a real one costs
    the client's computer nothing. Benchmarks of hundreds of clients on one machine use
    this source so that what they measure is the clients, not the simulated hands.
    """

    def __init__(self, value: int = 100) -> None:
        self.value = value
        self._rows: dict[str, np.ndarray] = {}

    def block(self, name: str, t_s: np.ndarray) -> np.ndarray:
        row = self._rows.get(name)
        if row is None:
            spec = stream(name)
            row = self._rows[name] = np.full((1, *spec.shape), self.value, dtype=spec.dtype)
        return np.repeat(row, len(t_s), axis=0)


def serve_glove_clients(endpoint: str, data: str, ids: list[str], ready_file: str, *, rate_hz: float,
                        live_hz: float | None = None, still: bool = False, shared_session: bool = False,
                        keep_truth: bool = False, ports: dict[str, dict] | None = None) -> None:
    """Run one glove client per id, connected to ``endpoint``, until stdin closes.

    ``ready_file`` is created once every client runs; each client records under ``data/<id>``.
    Each client's glove is simulated in this process, unless ``ports`` gives every id the
    driver configuration of a glove simulated elsewhere (:func:`serve_gloves`). ``still``
    gives every glove simulated here a :class:`StillHand`. They are served by one thread
    (:class:`~acq_wire.streaming.SimulatorGroup`: a real device costs its client's computer
    nothing, and a thread per simulated one woke for every record of every device).
    ``shared_session``: the process's clients serve on one Zenoh session
    (:meth:`AcqClient.serve`; no credentials here), not one each. ``keep_truth``: the
    simulators here note the true instant of every record they send, and a line ``truth
    PATH`` on stdin writes them, one ``PATH/<id>.csv`` per client in ``handle simulate
    --truth``'s format, then ``PATH/done``.
    """
    import zenoh

    stop = threading.Event()
    threads: list[threading.Thread] = []
    extra: dict[str, Any] = {} if live_hz is None else {"live_hz": live_hz}
    shared = None
    if shared_session:
        with starting_at_priority("worker network"):  # as a client's own session (AcqClient)
            shared = zenoh.open(ZenohSettings(connect=[endpoint]).client_config())
    gloves = None
    try:
        if ports is None:
            gloves = _Gloves(ids, rate_hz=rate_hz, still=still, keep_truth=keep_truth)
            ports = gloves.ports()
        for cid in ids:
            dev = driver_class("cyberglove")(**ports[cid], rate_hz=rate_hz)
            client = AcqClient(dev, ClientOptions(cid, os.path.join(data, cid), ZenohSettings(connect=[endpoint]), **extra))
            t = threading.Thread(target=client.serve, args=(stop, shared), name=f"client {cid}")
            t.start()
            threads.append(t)
        open(ready_file, "w").close()
        _serve_stdin(gloves)
    finally:
        stop.set()
        for t in threads:
            t.join(15)
        if gloves is not None:
            gloves.stop()
        if shared is not None:
            shared.close()


def serve_gloves(ids: list[str], ports_file: str, *, rate_hz: float, still: bool = False,
                 keep_truth: bool = False) -> None:
    """Simulate one glove per id in this process until stdin closes: the hardware of clients
    in other processes (:func:`serve_glove_clients` with ``ports``). The thread that serves
    them runs in the real-time class where that is allowed (it plays hardware, and nothing
    else runs here), else at the hardware's nice value.

    ``ports_file`` is written (whole, by a rename) with each id's driver configuration as
    JSON once every glove runs. ``still`` and ``keep_truth`` (and the ``truth PATH`` lines
    on stdin) are those of :func:`serve_glove_clients`.
    """
    gloves = _Gloves(ids, rate_hz=rate_hz, still=still, keep_truth=keep_truth, realtime=True)
    try:
        part = ports_file + ".part"
        with open(part, "w") as f:
            json.dump(gloves.ports(), f)
        os.replace(part, ports_file)
        _serve_stdin(gloves)
    finally:
        gloves.stop()


class _Gloves:
    """Simulated gloves, one per id, served by one thread."""

    def __init__(self, ids: list[str], *, rate_hz: float, still: bool, keep_truth: bool,
                 realtime: bool = False) -> None:
        self.sims: dict[str, CyberGloveSimulator] = {}
        self._group: SimulatorGroup | None = None
        try:
            for cid in ids:
                self.sims[cid] = open_simulator("cyberglove", rate_hz=rate_hz, keep_truth=keep_truth,
                                                **({"source": StillHand()} if still else {}))
            self._group = SimulatorGroup(list(self.sims.values()), realtime=realtime).start()
        except BaseException:
            self.stop()
            raise

    def ports(self) -> dict[str, dict]:
        """Each id's driver configuration (its port)."""
        return {cid: sim.driver_config for cid, sim in self.sims.items()}

    def stop(self) -> None:
        if self._group is not None:
            self._group.stop()
        else:
            for s in self.sims.values():
                s.stop()


def _serve_stdin(gloves: _Gloves | None) -> None:
    """Answer ``truth PATH`` lines on stdin (for the gloves simulated here, if any) until it closes."""
    for line in sys.stdin:
        cmd, _, path = line.strip().partition(" ")
        if cmd == "truth" and gloves is not None:
            write_truths(path, gloves.sims)



def write_truths(folder: str, sims: dict) -> None:
    """Each simulator's true record instants so far as ``folder/<id>.csv`` (``seq,t_ns``, as
    ``handle simulate --truth`` writes them), then ``folder/done``, so a reader never sees half."""
    from .cli import write_truth

    os.makedirs(folder, exist_ok=True)
    for cid, sim in sims.items():
        write_truth(os.path.join(folder, f"{cid}.csv"), list(sim.truth or []))
    open(os.path.join(folder, "done"), "w").close()
