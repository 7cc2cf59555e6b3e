"""A CAN device's simulator and its acquisition client in one process of their own.

python-can's ``virtual`` bus exists only inside one process, so on a machine
without ``vcan0`` a CAN device's simulator and the client reading it must share a
process. Giving that pair its own process (rather than the local lab's) keeps
its file writing from delaying the other simulators. Any device whose simulator's
transport is CAN runs here (the local lab starts one such process per CAN device).

    python -m replay.can_host DEVICE --connect EP --id ID --data DIR [--replay FILE --speed X]

Runs until SIGTERM/SIGINT. A line ``anchor <monotonic seconds>`` on standard
input sets the simulator's schedule anchor (see :mod:`acq_wire.streaming`).
"""

from __future__ import annotations

import argparse
import logging
import os
import signal
import sys
import threading
from typing import Any


def _read_anchor_lines(sim, stop: threading.Event) -> None:
    # os.read on the descriptor, not sys.stdin: this daemon thread may still be blocked in the
    # read when the interpreter exits, and a buffered reader's lock held then ends the process
    # with "Fatal Python error: _enter_buffered_busy" (as handle client --exit-with-stdin did).
    pending = b""
    while True:
        try:
            chunk = os.read(0, 4096)
        except OSError:
            break
        if not chunk:
            break
        *lines, pending = (pending + chunk).split(b"\n")
        for line in lines:
            word, _, value = line.decode("ascii", "replace").strip().partition(" ")
            if word == "anchor":
                sim.anchor = float(value)
    stop.set()  # the lab closed our standard input: it is gone, so are we


def main(device: str, connect: str, client_id: str, data_dir: str, *, replay: str | None = None,
         speed: float = 1.0, rate_hz: float | None = None) -> int:
    from acq_clients.client import AcqClient
    from acq_clients.client_options import ClientOptions
    from acq_clients.devices import driver_class
    from acq_clients.malloc_arenas import limit_malloc_arenas
    from acq_common.zenoh_config import ZenohSettings
    from importers import load

    from .recorded import RecordedSource
    from .simulators import open_simulator

    limit_malloc_arenas()  # as any client process (handle client), before its threads start

    source = RecordedSource(load(replay), speed=speed) if replay else None
    sim = open_simulator(device, rate_hz=rate_hz, source=source,
                         schedule=source.schedule if source is not None else None)
    stop = threading.Event()
    for sig in (signal.SIGINT, signal.SIGTERM):
        signal.signal(sig, lambda *_: stop.set())
    threading.Thread(target=_read_anchor_lines, args=(sim, stop), daemon=True).start()
    sim.start()
    try:
        scale: dict[str, Any] = {"clock_scale": speed} if speed != 1.0 else {}  # its rates are judged at the replay's speed
        dev = driver_class(device)(**sim.driver_config, **scale)
        opts = ClientOptions(client_id=client_id, data_dir=data_dir, zenoh=ZenohSettings(connect=[connect]))
        AcqClient(dev, opts).serve(stop)
    finally:
        sim.stop()
    return 0


if __name__ == "__main__":
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("device", help="the CAN device to simulate and record")
    ap.add_argument("--connect", required=True, help="coordinator endpoint, e.g. tcp/127.0.0.1:7447")
    ap.add_argument("--id", required=True, dest="client_id", help="client id")
    ap.add_argument("--data", required=True, help="folder for the recordings")
    ap.add_argument("--replay", help="a recorded file of the device to play back instead of the built-in signals")
    ap.add_argument("--speed", type=float, default=1.0, help="replay speed (default 1)")
    ap.add_argument("--rate", type=float, help="simulator rate in Hz (default: the catalog's)")
    a = ap.parse_args()
    logging.basicConfig(level=logging.WARNING, format="%(asctime)s %(levelname)s %(name)s: %(message)s")
    sys.exit(main(a.device, a.connect, a.client_id, a.data, replay=a.replay, speed=a.speed, rate_hz=a.rate))
