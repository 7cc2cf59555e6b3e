"""``handle live`` (the Foxglove bridge) and ``handle console`` (the operator console in a browser)."""

from __future__ import annotations

import argparse
import signal
import threading

from .feed import DEFAULT_RATE_HZ


def register(subparsers) -> None:
    from acq_server.commands import operator_args

    p = subparsers.add_parser("live", help="serve the lab's live samples to Foxglove (WebSocket protocol)",
                              description="Subscribe to every client's decimated live samples and serve them to "
                                          "Foxglove over its WebSocket protocol, one topic per stream. The coordinator "
                                          "is found at --connect, else $HANDLE_CONNECT, else the [zenoh] connect of "
                                          "--config or $HANDLE_CONFIG, else tcp/127.0.0.1:7447.")
    operator_args(p)
    p.add_argument("--foxglove", metavar="HOST:PORT", default="127.0.0.1:8765",
                   help="where Foxglove connects (default 127.0.0.1:8765; 0.0.0.0:PORT for other computers)")
    _rate_arg(p)
    p.add_argument("--write-layout", metavar="FILE",
                   help="write a Foxglove layout of the lab (client ids as in --ids) to FILE and exit")
    p.add_argument("--ids", default="", help="client ids for --write-layout, as device=id,... "
                   "(default: each device's name, as in 'handle demo')")
    p.set_defaults(func=cmd_live)

    p = subparsers.add_parser("console", help="serve the operator console (clients, runs, live plots) to a browser",
                              description="Serve the operator console to a browser: the clients and their health, "
                                          "run start/stop/note, and live plots of every stream. The coordinator is "
                                          "found at --connect, else $HANDLE_CONNECT, else the [zenoh] connect of "
                                          "--config or $HANDLE_CONFIG, else tcp/127.0.0.1:7447.")
    operator_args(p)
    p.add_argument("--http", metavar="HOST:PORT", default="127.0.0.1:8080",
                   help="where the browser connects (default 127.0.0.1:8080)")
    _rate_arg(p)
    p.set_defaults(func=cmd_console)


def _rate_arg(p: argparse.ArgumentParser) -> None:
    p.add_argument("--rate", type=float, default=DEFAULT_RATE_HZ,
                   help=f"most live samples a second per stream (default {DEFAULT_RATE_HZ:g}; the clients "
                        "publish at their --live-hz, default 30)")


def host_port(text: str, what: str) -> tuple[str, int]:
    """``HOST:PORT`` -> (host, port); port 0 picks a free one."""
    from acq_common.errors import ConfigError

    host, sep, port = text.rpartition(":")
    if not sep or not host or not port.isdigit() or not 0 <= int(port) <= 65535:
        raise ConfigError(f"{what} {text!r}: give HOST:PORT, e.g. 127.0.0.1:8765")
    return host.strip("[]"), int(port)


def _session(args: argparse.Namespace):
    from acq_common import messages
    from acq_common.zenoh_config import load_config, open_session, settings_from

    conf, base = load_config(args)
    settings = settings_from(args, conf, base)
    where = settings.where()
    z = open_session(settings.client_config(wait=False), f"cannot reach the coordinator at {where}")
    return z, messages.Keys(settings.prefix), where


def _feed_factory(z, keys, args):
    from .feed import LabFeed

    return lambda **callbacks: LabFeed(z, keys, rate_hz=args.rate, timeout=args.timeout, **callbacks)


def _run_until_stopped() -> None:
    stop = threading.Event()
    for sig in (signal.SIGINT, signal.SIGTERM):
        signal.signal(sig, lambda *_: stop.set())
    while not stop.wait(0.2):  # a timeout: a signal taken by a Zenoh thread only sets a flag for this one
        pass


def cmd_live(args: argparse.Namespace) -> int:
    from acq_common.errors import ConfigError

    if args.write_layout:
        from .layout import lab_layout, parse_ids

        with open(args.write_layout, "w", encoding="utf-8") as f:
            f.write(lab_layout(parse_ids(args.ids)))
        print(f"Foxglove layout written to {args.write_layout}")
        return 0
    if not args.rate > 0:
        raise ConfigError(f"--rate {args.rate:g}: give a rate above 0 Hz")
    from .live import FoxgloveBridge

    host, port = host_port(args.foxglove, "--foxglove")
    z, keys, where = _session(args)
    with z:
        try:
            bridge = FoxgloveBridge(_feed_factory(z, keys, args), host, port)
        except RuntimeError as exc:  # the Foxglove server could not bind
            raise ConfigError(f"cannot serve Foxglove on {host}:{port}: {exc}") from exc
        with bridge:
            print(f"live view for Foxglove on ws://{host}:{bridge.port} (lab at {where}, "
                  f"up to {args.rate:g} samples/s per stream); Ctrl-C to stop", flush=True)
            _run_until_stopped()
    return 0


def cmd_console(args: argparse.Namespace) -> int:
    from acq_common.errors import ConfigError

    if not args.rate > 0:
        raise ConfigError(f"--rate {args.rate:g}: give a rate above 0 Hz")
    from .web import Console

    host, port = host_port(args.http, "--http")
    z, keys, where = _session(args)
    with z:
        try:
            console = Console(_feed_factory(z, keys, args), host, port)
        except OSError as exc:
            raise ConfigError(f"cannot serve the console on {host}:{port}: {exc.strerror or exc}") from exc
        with console:
            print(f"operator console on http://{host}:{console.port}/ (lab at {where}); Ctrl-C to stop", flush=True)
            _run_until_stopped()
    return 0
