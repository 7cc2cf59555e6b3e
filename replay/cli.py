"""Commands that drive simulated devices: ``handle simulate DEVICE``.

``handle simulate cyberglove`` starts the glove simulator on a new
pseudo-terminal and prints how to connect a client to it; it runs until
Ctrl-C. ``--port URL`` serves on a serial port or pyserial URL instead (e.g.
one end of a null-modem cable); ``--can-interface``/``--can-channel`` choose
the bus of the CAN devices.
"""

from __future__ import annotations

import argparse
import shlex
import sys
import warnings
from typing import Any

import numpy as np

from acq_common.errors import SimulateError
from acq_common.transports import CAN, SERIAL, Transport, link_argv

from .simulators import SIMULATORS, simulator_transport

# The flags of this command that choose each transport's link: (argument name, flag), and how
# an error message lists them. A new transport adds its row.
LINK_FLAGS: dict[Transport, tuple[tuple[tuple[str, str], ...], str]] = {
    SERIAL: ((("pty", "--pty"), ("port", "--port")), "--pty or --port"),
    CAN: ((("can_interface", "--can-interface"), ("can_channel", "--can-channel")), "--can-interface/--can-channel"),
}


def register(subparsers) -> None:
    p = subparsers.add_parser(
        "simulate", help="run a simulated device speaking the real wire protocol",
        description="Run one device simulator until Ctrl-C and print how to connect a client to it.",
        epilog="Example: handle simulate polhemus --rate 120, then in another terminal the printed "
               "'handle client polhemus --port /dev/pts/N'.",
    )
    p.add_argument("device", choices=sorted(SIMULATORS), help="device to simulate")
    p.add_argument("--rate", type=float, help="streaming rate in Hz (device default if omitted)")
    where = p.add_mutually_exclusive_group()
    where.add_argument("--pty", action="store_true", help="serve on a new pseudo-terminal (default for serial devices)")
    where.add_argument("--port", metavar="URL", help="serve on this serial port or pyserial URL instead")
    p.add_argument("--can-interface", help="python-can interface for CAN devices (virtual, socketcan, ...)")
    p.add_argument("--can-channel", help="python-can channel for CAN devices (vcan0, can0, ...)")
    p.add_argument("--option", action="append", default=[], metavar="KEY=VALUE",
                   help="simulator option, e.g. sensors=18 (cyberglove) or stations=[1,2] (polhemus); "
                        "VALUE parsed as JSON when it can be")
    p.add_argument("--seconds", type=float, help="stop after this many seconds (default: run until Ctrl-C)")
    p.add_argument("--drift-ppm", type=float, default=0.0, metavar="PPM",
                   help="the simulated device clock's drift against the host clock in ppm (positive: runs fast; "
                        "default 0)")
    p.add_argument("--truth", metavar="FILE",
                   help="write each sample's true instant to FILE as CSV lines 'seq,t_ns' (the device counter "
                        "it carries, Unix ns when it was taken), to measure timestamp errors against")
    p.add_argument("--garbage", type=float, metavar="RATE",
                   help="line noise for tests and cabling checks (serial devices): RATE bursts per second on "
                        "average (Poisson arrivals), each sent raw just before the next record; the bursts take "
                        "turns: 1-64 random bytes, 1-64 bytes half of them the protocol's record delimiters and "
                        "headers, one record look-alike with random contents (docs/testing.md). None may be "
                        "recorded as a sample: the client counts them as parse errors or rejected frames")
    p.set_defaults(func=run_simulate)


def simulator_options(args: argparse.Namespace) -> dict[str, Any]:
    """The ``open()`` keyword arguments for the chosen device and link options."""
    opts: dict[str, Any] = {"rate_hz": args.rate, "drift_ppm": args.drift_ppm, "keep_truth": bool(args.truth)}
    _check_link_flags(args)
    if args.port:
        opts["url"] = args.port
    if args.can_interface:
        opts["interface"] = args.can_interface
    if args.can_channel:
        opts["channel"] = args.can_channel
    if args.rate is not None and not args.rate > 0:
        raise SimulateError(f"--rate must be positive, not {args.rate}")
    serial = simulator_transport(args.device) is SERIAL
    if getattr(args, "garbage", None) is not None and (not serial or not args.garbage > 0):
        raise SimulateError(f"--garbage is a positive rate for serial devices, not {args.garbage} for {args.device}")
    from acq_clients.devices.options import parse_options

    opts.update(parse_options(args.option))
    return opts


def _check_link_flags(args: argparse.Namespace) -> None:
    """Refuse the link flags of another transport than the simulated device's."""
    transport = simulator_transport(args.device)
    for other, (flags, _) in LINK_FLAGS.items():
        if other is not transport and any(getattr(args, name) for name, _ in flags):
            raise SimulateError(f"{args.device} is a {transport.title} device: use {LINK_FLAGS[transport][1]}, "
                                f"not {'/'.join(flag for _, flag in flags)}")


def client_command(device: str, driver_config: dict[str, Any]) -> str:
    """The ``handle client`` command line that connects to a simulator."""
    return shlex.join(["handle", "client", device, *link_argv(driver_config, simulator_transport(device))])


def run_simulate(args: argparse.Namespace) -> int:
    import signal
    import threading

    from .simulators import open_simulator

    opts = simulator_options(args)
    try:
        sim = open_simulator(args.device, **opts)
    except (OSError, ValueError, TypeError) as exc:  # TypeError: an option the simulator does not take
        raise SimulateError(f"cannot start the {args.device} simulator: {exc}") from exc
    stop = threading.Event()
    previous = {s: signal.signal(s, lambda *_: stop.set()) for s in (signal.SIGINT, signal.SIGTERM)}
    noise = None
    try:
        sim.start()
        if args.garbage:
            from .garbage import GarbageInjector

            noise = GarbageInjector(args.device, sim, args.garbage).start()
        _announce(args.device, sim, args.seconds)
        stop.wait(args.seconds)
    finally:
        if noise is not None:
            noise.stop()
        sim.stop()
        for s, handler in previous.items():
            signal.signal(s, handler)
    print(f"{args.device} simulator stopped after {sim.records_sent} records", flush=True)
    if noise is not None:
        print(f"garbage sent: {sum(noise.bursts.values())} bursts ({', '.join(f'{k} {n}' for k, n in noise.bursts.items())}),"
              f" {noise.bytes_sent} bytes", flush=True)
    if args.truth:
        write_truth(args.truth, sim.truth or [])
        print(f"wrote {len(sim.truth or [])} true sample instants to {args.truth}", flush=True)
    return 0


def write_truth(path: str, truth: list[tuple[int, int]]) -> None:
    """Each sample's true instant as CSV ``seq,t_ns`` (with a header line)."""
    try:
        with open(path, "w", encoding="ascii") as f:
            f.write("seq,t_ns\n")
            f.writelines(f"{q},{t}\n" for q, t in truth)
    except OSError as exc:
        raise SimulateError(f"cannot write the truth file {path}: {exc.strerror}") from exc


def read_truth(path: str) -> np.ndarray:
    """A truth file of :func:`write_truth`: ``(n, 2)`` int64, ``seq`` and ``t_ns``."""
    try:
        with warnings.catch_warnings():
            warnings.filterwarnings("ignore", "loadtxt: input contained no data", UserWarning)  # no sample yet
            return np.loadtxt(path, delimiter=",", skiprows=1, dtype=np.int64, ndmin=2).reshape(-1, 2)
    except (OSError, ValueError) as exc:
        raise SimulateError(f"cannot read the truth file {path}: {exc}") from exc


def _announce(device: str, sim: Any, seconds: float | None) -> None:
    config = sim.driver_config
    where = config.get("port") or config.get("address") or f"{config.get('interface')} channel {config.get('channel')}"
    print(f"{device} simulator on {where} at {sim.rate_hz:g} Hz", flush=True)
    print(f"connect with: {client_command(device, config)}", flush=True)
    if config.get("interface") == "virtual":
        print("note: python-can 'virtual' buses reach only this process; "
              "use --can-interface socketcan --can-channel vcan0 for other programs", flush=True)
    print(f"running for {seconds:g} s" if seconds else "running until Ctrl-C", file=sys.stderr, flush=True)
