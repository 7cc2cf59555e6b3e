"""Across a router hop: scheduled-start spread and the time reference, clients on the
coordinator's router against clients behind a room router (loopback).

    python -m bench.bench_topology [--clients 8] [--runs 3]

Half the clients connect to the coordinator directly, half to a room router
(``handle router``) that peers with the coordinator's; every run starts all of them.
Prints, per side: command round trip (``ping``), the clients' clock-offset error bounds
(delay/2 of the 4-timestamp probes, which go through the hop), and the first sample of
each file minus the scheduled start (client stamp + measured offset; gloves at 150 Hz,
one period 6.7 ms). Asserts nothing.
"""

from __future__ import annotations

import argparse
import os
import sys
import tempfile
import time

import numpy as np

REPO = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
sys.path.insert(0, REPO)

from bench.bench_coordinator import _client_proc, _settings  # noqa: E402
from replay.processes import Proc, endpoint  # noqa: E402

RATE = 150.0


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--clients", type=int, default=8, help="clients in all, half behind the room router (default 8)")
    ap.add_argument("--runs", type=int, default=3)
    ap.add_argument("--pings", type=int, default=500)
    args = ap.parse_args(argv)
    with tempfile.TemporaryDirectory(prefix="bench-topology-") as tmp:
        run(tmp, args.clients, args.runs, args.pings)
    return 0


def run(tmp: str, n: int, runs: int, pings: int) -> None:
    from acq_server.coordinator import Coordinator
    from importers import load
    from replay.simulators import open_simulator

    coord_ep, room_ep = endpoint(), endpoint()
    sims = [open_simulator("cyberglove", rate_hz=RATE).start() for _ in range(n)]
    procs: list[Proc] = []
    side = {f"g{i}": ("direct" if i % 2 == 0 else "hop") for i in range(n)}
    with Coordinator(os.path.join(tmp, "server"), _settings(listen=[coord_ep]), session="hop") as coord:
        try:
            router = Proc(["router", "--listen", room_ep, "--connect", coord_ep], os.path.join(tmp, "router.log"))
            procs.append(router)
            router.wait_log("router ready", 30)
            for (cid, where), sim in zip(side.items(), sims):
                ep = coord_ep if where == "direct" else room_ep
                procs.append(_client_proc(tmp, ep, cid, sim.driver_config["port"], RATE))
            coord.wait_for_clients(list(side), 60)
            coord.registry.wait(lambda c: all((c[i].status or {}).get("clock") for i in side), 30)
            rtt = {w: [] for w in ("direct", "hop")}
            for cid, where in side.items():
                for _ in range(pings // n + 10):
                    t = time.perf_counter_ns()
                    coord.call(cid, "ping")
                    rtt[where].append((time.perf_counter_ns() - t) / 1e3)
            lag = {w: [] for w in ("direct", "hop")}
            err = {w: [] for w in ("direct", "hop")}
            for _ in range(runs):
                res = coord.run_start(at_s=0.5)
                time.sleep(1.0)
                stop = coord.run_stop(at_s=0.3)
                for cid, where in side.items():
                    path = os.path.join(tmp, cid, "hop", f"run-{res['run']:03d}", f"{cid}.mcap")
                    rec = load(path)
                    t0 = int(rec.streams["cyberglove/joints"].t_ns[0])
                    clock = stop["clients"][cid].get("clock") or {}
                    lag[where].append((t0 + (clock.get("offset_ns") or 0) - res["at_ns"]) / 1e6)
                    err[where].extend(r.error_ns / 1e3 for r in rec.clock if r.kind == "offset")
            every = np.array(lag["direct"] + lag["hop"])
            print(f"{n} clients at {RATE:g} Hz (half behind a room router), {runs} runs; one period "
                  f"{1e3 / RATE:.2f} ms")
            for where in ("direct", "hop"):
                r, lg, e = np.array(rtt[where]), np.array(lag[where]), np.array(err[where])
                print(f"  {where:6}: ping p50 {np.percentile(r, 50):.0f} us p99 {np.percentile(r, 99):.0f} us; "
                      f"clock error bound median {np.median(e):.0f} us max {e.max():.0f} us; first sample - start "
                      f"min {lg.min():+.2f} median {np.median(lg):+.2f} max {lg.max():+.2f} ms")
            print(f"  all clients: first-sample spread {every.max() - every.min():.2f} ms; "
                  f"none before the start: {bool((every >= 0).all())}")
        finally:
            for p in procs:
                p.close()
            for s in sims:
                s.stop()


if __name__ == "__main__":
    raise SystemExit(main())
