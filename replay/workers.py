"""Many simulated glove clients in one process, for benchmarks of labs larger than the machine.

A benchmark starts a few such worker processes (``python -m bench.X --worker ...``), each
running a share of the clients, instead of one process per client.
"""

from __future__ import annotations

import os
import sys
import threading

from acq_clients.client import AcqClient, ClientOptions
from acq_clients.devices import driver_class
from acq_common.zenoh_config import ZenohSettings

from .simulators import open_simulator


def serve_glove_clients(endpoint: str, data: str, ids: list[str], ready_file: str, *, rate_hz: float,
                        live_hz: float | None = None) -> None:
    """Run one glove simulator and client per id, connected to ``endpoint``, until stdin closes.

    ``ready_file`` is created once every client runs; each client records under ``data/<id>``.
    The simulators look at their stop flag only every half second (hundreds of them in a
    few processes would otherwise wake 20 times a second each for nothing).
    """
    stop = threading.Event()
    threads, sims = [], []
    extra = {} if live_hz is None else {"live_hz": live_hz}
    try:
        for cid in ids:
            sim = open_simulator("cyberglove", rate_hz=rate_hz)
            sim.poll_s = 0.5
            sim.start()
            sims.append(sim)
            dev = driver_class("cyberglove")(**sim.driver_config, rate_hz=rate_hz)
            client = AcqClient(dev, ClientOptions(cid, os.path.join(data, cid), ZenohSettings(connect=[endpoint]), **extra))
            t = threading.Thread(target=client.serve, args=(stop,), name=f"client {cid}")
            t.start()
            threads.append(t)
        open(ready_file, "w").close()
        sys.stdin.read()
    finally:
        stop.set()
        for t in threads:
            t.join(15)
        for s in sims:
            s.request_stop()
        for s in sims:
            s.stop()
