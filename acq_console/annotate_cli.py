"""``handle annotate [serve] SESSION_DIR --http HOST:PORT``: the annotation page in a browser.

The ``annotate`` group and its other actions are registered by
:mod:`importers.annotate_cli`; this module adds the group's default action, the page
(:mod:`.annotate_web`), which needs the console's web stack and so lives here.
"""

from __future__ import annotations

import argparse

DEFAULT_HTTP = "127.0.0.1:8090"


def register(subparsers) -> None:
    from importers.annotate_cli import DEFAULT_ACTION

    group = subparsers.choices.get("annotate")
    if group is None:
        return
    actions = next(a for a in group._actions if isinstance(a, argparse._SubParsersAction))
    p = actions.add_parser(
        DEFAULT_ACTION, help="serve the annotation page: a run's camera views side by side, its signals, notes "
                             "and labels on a timeline, labels made with the keyboard (the default action)",
        description="Serve a browser page to label a collected session: pick a run, watch its camera views side "
                    "by side synchronised on the coordinator's clock (play, pause, step a frame, jump to a time, "
                    "speed), its device signals, notes, markers and labels on a timeline, and make labels with "
                    "the dictionary's keys. Labels are stored as 'handle annotate add' stores them.",
        epilog=f"examples:\n  handle annotate pilot-01 --http {DEFAULT_HTTP} --annotator alice\n"
               "  handle annotate serve pilot-01 --http 0.0.0.0:8090 --dictionary lab-labels.toml")
    p.add_argument("session", help="session folder (with session.json and run-NNN folders)")
    p.add_argument("--http", metavar="HOST:PORT", default=DEFAULT_HTTP,
                   help=f"where the browser connects (default {DEFAULT_HTTP}, this computer only; "
                        "0.0.0.0:PORT for other computers)")
    p.add_argument("--annotator", default="", help="the annotator's name the page starts with (it can be changed there)")
    p.add_argument("--dictionary", metavar="FILE",
                   help="label dictionary (TOML or JSON; default: the shipped grasp primitives and in-hand "
                        "manipulation categories)")
    p.set_defaults(func=cmd_serve)


def cmd_serve(args: argparse.Namespace) -> int:
    from acq_common.errors import ConfigError

    from .annotate_data import AnnotationSession
    from .annotate_web import AnnotationServer
    from .cli import _run_until_stopped, host_port

    host, port = host_port(args.http, "--http")
    session = AnnotationSession(args.session, args.dictionary, args.annotator)
    try:
        server = AnnotationServer(session, host, port)
    except OSError as exc:
        raise ConfigError(f"cannot serve the annotation page on {host}:{port}: {exc.strerror or exc}") from exc
    runs = session.infos()
    with server:
        print(f"annotation page on http://{host}:{server.port}/ (session {session.name}, {len(runs)} run(s), "
              f"dictionary {session.dictionary.source}); Ctrl-C to stop", flush=True)
        _run_until_stopped()
    return 0
