"""The long-running programs of the lab's central computer: ``handle server`` (the
coordinator and its router) and ``handle router`` (a room's router). Both end cleanly on
SIGTERM or Ctrl-C and read their access-control files again on SIGHUP."""

from __future__ import annotations

import argparse
import os
import sys

# -- server ---------------------------------------------------------------------------
SHUTDOWN_GRACE_S = 20.0  # a stopped coordinator waits up to 10 s for a running command, then closes


def run_server(args: argparse.Namespace) -> int:
    import faulthandler
    import logging
    import signal
    import threading

    from acq_common import messages
    from acq_common.cli import setup_logging
    from acq_common.priority import raise_process_priority
    from acq_common.zenoh_config import load_toml, settings_from

    from .coordinator import Coordinator

    setup_logging(logging.INFO)
    if not args.normal_priority:
        raise_process_priority("coordinator")
    conf = load_toml(args.config) if args.config else {}
    base = os.path.dirname(os.path.abspath(args.config)) if args.config else "."
    table = conf.get("server", {})
    data = args.data or table.get("data") or "data"
    if args.config and not args.data and not os.path.isabs(data):
        data = os.path.join(base, data)
    settings = settings_from(args, conf, base)
    stop = threading.Event()
    for sig in (signal.SIGINT, signal.SIGTERM):
        signal.signal(sig, lambda *_: stop.set())
    insecure = bool(args.insecure_open_network or table.get("insecure_open_network", False))
    with Coordinator(data, settings, session=args.session or table.get("session"),
                     insecure_open_network=insecure) as coord:
        if coord.warning:
            print(f"WARNING: {coord.warning}. Anyone on the network is trusted.", file=sys.stderr, flush=True)
        access = "access control from " + settings.roles_file if settings.roles_file else "no access control"
        print(f"coordinator ready: session {coord.session.name}, data {data}, "
              f"listening on {', '.join(settings.listen or [messages.DEFAULT_LISTEN])} ({access})", flush=True)
        reload = threading.Event()
        signal.signal(signal.SIGHUP, lambda *_: reload.set())  # read roles.toml / users.txt again
        while not stop.wait(0.2):  # a timeout: a signal taken by a Zenoh thread only sets a flag for this one
            if reload.is_set():
                reload.clear()
                _reload(coord)
        # A stop must end the server even if closing hangs (docs/results/observations.md), and
        # the session document is saved at every change, so nothing is lost: past
        # SHUTDOWN_GRACE_S every thread's stack goes to stderr, then it exits.
        faulthandler.dump_traceback_later(SHUTDOWN_GRACE_S, exit=True)
    faulthandler.cancel_dump_traceback_later()
    return 0


def _reload(coord) -> None:
    from acq_common.errors import HandleError

    try:
        took = coord.reload_access()
    except HandleError as exc:
        print(f"reload refused, the router goes on with the files it had: {exc}", file=sys.stderr, flush=True)
        return
    print(f"access control reloaded: router re-opened in {took * 1e3:.0f} ms", flush=True)


def run_router(args: argparse.Namespace) -> int:
    import logging
    import signal
    import threading

    from acq_common.errors import ConfigError
    from acq_common.zenoh_config import CONNECT_ENV, exposure, load_toml, settings_from

    from .router import serve_router

    logging.basicConfig(level=logging.INFO, format="%(asctime)s %(levelname)s %(name)s: %(message)s")
    conf = load_toml(args.config) if args.config else {}
    base = os.path.dirname(os.path.abspath(args.config)) if args.config else "."
    # asked first: with no endpoint to peer with, the settings would read --listen as where to connect
    if not (args.connect or conf.get("zenoh", {}).get("connect") or os.environ.get(CONNECT_ENV, "").strip()):
        raise ConfigError("a room router needs --connect (or [zenoh] connect, or $HANDLE_CONNECT): "
                          "the coordinator's router, or another room's")
    settings = settings_from(args, conf, base)
    # the same rule as the coordinator's: beyond loopback only with credentials, or said loudly
    warning = exposure(settings, insecure_open_network=args.insecure_open_network, need_roles=False)
    if warning:
        print(f"WARNING: {warning}. Anyone on the network is trusted.", file=sys.stderr, flush=True)
    stop, reload = threading.Event(), threading.Event()
    for sig in (signal.SIGINT, signal.SIGTERM):
        signal.signal(sig, lambda *_: stop.set())
    signal.signal(signal.SIGHUP, lambda *_: reload.set())  # read roles.toml / users.txt again

    def ready(_session) -> None:
        access = f"access control from {settings.roles_file}" if settings.roles_file else "no access control"
        print(f"router ready: listening on {', '.join(settings.listen or ['tcp/0.0.0.0:7447'])}, "
              f"peering with {', '.join(settings.connect)} ({access})", flush=True)
    serve_router(settings, stop, on_ready=ready, reload=reload)
    return 0


# -- operator commands ----------------------------------------------------------------
