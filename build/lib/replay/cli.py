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

from .simulators import SIMULATORS

CAN_DEVICES = ("rubik",)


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
    p.set_defaults(func=run_simulate)


def simulator_options(args: argparse.Namespace) -> dict[str, Any]:
    """The ``open()`` keyword arguments for the chosen device and link options."""
    opts: dict[str, Any] = {"rate_hz": args.rate, "drift_ppm": args.drift_ppm, "keep_truth": bool(args.truth)}
    is_can = args.device in CAN_DEVICES
    if is_can and (args.pty or args.port):
        raise SimulateError(f"{args.device} is a CAN device: use --can-interface/--can-channel, not --pty/--port")
    if not is_can and (args.can_interface or args.can_channel):
        raise SimulateError(f"{args.device} is a serial device: use --pty or --port, not --can-interface/--can-channel")
    if args.port:
        opts["url"] = args.port
    if args.can_interface:
        opts["interface"] = args.can_interface
    if args.can_channel:
        opts["channel"] = args.can_channel
    if args.rate is not None and not args.rate > 0:
        raise SimulateError(f"--rate must be positive, not {args.rate}")
    from acq_clients.devices.options import parse_options

    opts.update(parse_options(args.option))
    return opts


def client_command(device: str, driver_config: dict[str, Any]) -> str:
    """The ``handle client`` command line that connects to a simulator."""
    words = ["handle", "client", device]
    for key, value in driver_config.items():
        if key == "port":
            words += ["--port", str(value)]
        elif key == "interface":
            words += ["--can-interface", str(value)]
        elif key == "channel":
            words += ["--can-channel", str(value)]
        else:
            words += ["--option", f"{key}={value}"]
    return shlex.join(words)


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
    try:
        sim.start()
        _announce(args.device, sim, args.seconds)
        stop.wait(args.seconds)
    finally:
        sim.stop()
        for s, handler in previous.items():
            signal.signal(s, handler)
    print(f"{args.device} simulator stopped after {sim.records_sent} records", flush=True)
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
    where = config.get("port") or f"{config.get('interface')} channel {config.get('channel')}"
    print(f"{device} simulator on {where} at {sim.rate_hz:g} Hz", flush=True)
    print(f"connect with: {client_command(device, config)}", flush=True)
    if config.get("interface") == "virtual":
        print("note: python-can 'virtual' buses reach only this process; "
              "use --can-interface socketcan --can-channel vcan0 for other programs", flush=True)
    print(f"running for {seconds:g} s" if seconds else "running until Ctrl-C", file=sys.stderr, flush=True)
