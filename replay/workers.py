"""Many simulated glove clients in one process, for benchmarks of labs larger than the machine.

A benchmark starts a few such worker processes (``python -m bench.X --worker ...``), each
running a share of the clients, instead of one process per client.
"""

from __future__ import annotations

import os
import sys
import threading

import numpy as np

from acq_clients.client import AcqClient, ClientOptions
from acq_clients.devices import driver_class
from acq_common.priority import starting_at_priority
from acq_common.zenoh_config import ZenohSettings
from formats.catalog import stream
from protocols.serving import SimulatorGroup

from .simulators import open_simulator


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
                        keep_truth: bool = False) -> None:
    """Run one glove simulator and client per id, connected to ``endpoint``, until stdin closes.

    ``ready_file`` is created once every client runs; each client records under ``data/<id>``.
    ``still`` gives every glove a :class:`StillHand`. The simulators are served by one thread
    (:class:`~protocols.serving.SimulatorGroup`: a real device costs its client's computer
    nothing, and a thread per simulated one woke for every record of every device).
    ``shared_session``: the process's clients serve on one Zenoh session
    (:meth:`AcqClient.serve`; no credentials here), not one each. ``keep_truth``: the
    simulators note the true instant of every record they send, and a line ``truth PATH`` on
    stdin writes them, one ``PATH/<id>.csv`` per client in ``handle simulate --truth``'s
    format, then ``PATH/done``.
    """
    import zenoh

    stop = threading.Event()
    threads, sims = [], []
    extra = {} if live_hz is None else {"live_hz": live_hz}
    shared = None
    if shared_session:
        with starting_at_priority("worker network"):  # as a client's own session (AcqClient)
            shared = zenoh.open(ZenohSettings(connect=[endpoint]).client_config())
    group = None
    try:
        for cid in ids:
            sims.append(open_simulator("cyberglove", rate_hz=rate_hz, keep_truth=keep_truth,
                                       **({"source": StillHand()} if still else {})))
        group = SimulatorGroup(sims).start()
        for cid, sim in zip(ids, sims):
            dev = driver_class("cyberglove")(**sim.driver_config, rate_hz=rate_hz)
            client = AcqClient(dev, ClientOptions(cid, os.path.join(data, cid), ZenohSettings(connect=[endpoint]), **extra))
            t = threading.Thread(target=client.serve, args=(stop, shared), name=f"client {cid}")
            t.start()
            threads.append(t)
        open(ready_file, "w").close()
        for line in sys.stdin:
            cmd, _, path = line.strip().partition(" ")
            if cmd == "truth":
                write_truths(path, dict(zip(ids, sims)))
    finally:
        stop.set()
        for t in threads:
            t.join(15)
        if group is not None:
            group.stop()
        else:
            for s in sims:
                s.stop()
        if shared is not None:
            shared.close()



def write_truths(folder: str, sims: dict) -> None:
    """Each simulator's true record instants so far as ``folder/<id>.csv`` (``seq,t_ns``, as
    ``handle simulate --truth`` writes them), then ``folder/done``, so a reader never sees half."""
    from .cli import write_truth

    os.makedirs(folder, exist_ok=True)
    for cid, sim in sims.items():
        write_truth(os.path.join(folder, f"{cid}.csv"), list(sim.truth or []))
    open(os.path.join(folder, "done"), "w").close()
