"""CPU of the thread that serves many simulated gloves (``acq_wire.streaming.SimulatorGroup``).

    python -m bench.bench_sim_group [--seconds 10] [--gloves 8] [--rate 100] [--still]

``--gloves`` CyberGlove simulators on ptys, served by one group thread as a benchmark's
worker serves its gloves (``replay.workers``); a child process opens every port, starts
the streams (``S``) and reads everything. Printed: records sent over ``--seconds``, the
group thread's CPU per record (µs) and in % of a core, and the bytes the reader got.
``--still`` gives every glove a hand that does not move (``replay.workers.StillHand``):
what the serving costs without the synthetic signal.
"""

from __future__ import annotations

import argparse
import os
import subprocess
import sys
import time

_READER = r"""
import select, sys, time
import serial
ports = [serial.Serial(p, 115200, timeout=0) for p in sys.argv[2:]]
for p in ports:
    p.write(b"S")
end = time.monotonic() + float(sys.argv[1])
got = 0
while time.monotonic() < end:
    for p in select.select(ports, [], [], 0.1)[0]:
        got += len(p.read(65536))
for p in ports:
    p.write(b"\x03")
print(got)
"""


def main(argv: list[str] | None = None) -> int:
    from acq_wire.streaming import SimulatorGroup
    from replay.simulators import open_simulator
    from replay.workers import StillHand

    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--seconds", type=float, default=10.0, help="measured time (default 10)")
    parser.add_argument("--gloves", type=int, default=8, help="simulated gloves in the group (default 8)")
    parser.add_argument("--rate", type=float, default=100.0, help="each glove's rate in Hz (default 100)")
    parser.add_argument("--still", action="store_true", help="gloves whose hand does not move")
    args = parser.parse_args(argv)
    extra = {"source": StillHand()} if args.still else {}
    sims = [open_simulator("cyberglove", rate_hz=args.rate, **extra) for _ in range(args.gloves)]
    group = SimulatorGroup(sims).start()
    ports = [s.driver_config["port"] for s in sims]
    reader = subprocess.Popen([sys.executable, "-c", _READER, str(args.seconds + 4.0), *ports], stdout=subprocess.PIPE)
    try:
        time.sleep(2.0)  # the streams started, the first records built
        assert group._thread is not None and group._thread.ident is not None
        clock = time.pthread_getcpuclockid(group._thread.ident)
        k0, c0, t0 = sum(s._k for s in sims), time.clock_gettime(clock), time.monotonic()
        time.sleep(args.seconds)
        k1, c1, t1 = sum(s._k for s in sims), time.clock_gettime(clock), time.monotonic()
        got = reader.communicate(timeout=30)[0].decode().strip()
    finally:
        if reader.poll() is None:
            reader.kill()
            reader.wait()
        group.stop()
    load = ", ".join(f"{x:.1f}" for x in os.getloadavg())
    n = max(1, k1 - k0)
    print(f"{args.gloves} gloves at {args.rate:g} Hz{' (still hands)' if args.still else ''}, load average {load}: "
          f"{k1 - k0} records in {t1 - t0:.1f} s, group thread {1e6 * (c1 - c0) / n:.1f} µs CPU a record, "
          f"{100 * (c1 - c0) / (t1 - t0):.1f} % of a core; the reader got {got} bytes")
    return 0


if __name__ == "__main__":
    sys.exit(main())
