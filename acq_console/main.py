"""The ``handle`` console script.

Subcommands live beside the code they drive: each package has a ``cli``
module with ``register(subparsers)``. This module only collects them, so the
table below is the one place that lists where commands come from. Handlers
import heavy dependencies inside themselves, keeping ``handle --help`` fast.
"""

from __future__ import annotations

import argparse
import importlib
import os
import signal
import sys
import threading

from acq_common.errors import HandleError

COMMAND_MODULES: tuple[str, ...] = (
    "importers.cli",
    "importers.labels_cli",
    "importers.annotate_cli",
    "acq_console.annotate_cli",
    "acq_synthetic.cli",
    "replay.cli",
    "replay.demo",
    "replay.session_replay",
    "acq_clients.cli",
    "acq_server.commands",
    "acq_server.session_cli",
    "acq_server.certs_cli",
    "acq_server.audit_cli",
    "acq_models.cli",
    "acq_models.exploration.cli",
    "acq_console.cli",
)


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="handle",
        description="Record hand-manipulation experiments from many devices, and turn the recordings into models.",
        epilog="Start with 'handle demo' (everything local, simulated devices). 'handle COMMAND --help' explains each command.",
    )
    parser.add_argument("--version", action="version", version=f"handle {version()}",
                        help="print the version of handle-acq and exit")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND")
    for name in COMMAND_MODULES:
        try:
            module = importlib.import_module(name)
        except ModuleNotFoundError as exc:
            if exc.name != name:
                raise
            continue
        module.register(sub)
    _describe(parser)
    return parser


def _describe(parser: argparse.ArgumentParser) -> None:
    """A (sub)command registered with only its one-line ``help`` shows that line as the
    description of its own ``--help`` page too, so no command's page starts empty."""
    for action in parser._actions:
        if isinstance(action, argparse._SubParsersAction):
            helps = {a.dest: a.help for a in action._choices_actions}
            for name, child in action.choices.items():
                line = helps.get(name)
                if not child.description and line:
                    child.description = line[0].upper() + line[1:] + "."
                _describe(child)


def version() -> str:
    """The installed version of handle-acq (``unknown`` when run from a checkout that is not installed)."""
    from importlib.metadata import PackageNotFoundError
    from importlib.metadata import version as dist_version

    try:
        return dist_version("handle-acq")
    except PackageNotFoundError:
        return "unknown"


def main(argv: list[str] | None = None) -> int:
    try:
        code = _main(argv)
        sys.stdout.flush()  # here, where a reader gone is caught, not at interpreter exit
        return code
    except BrokenPipeError:
        # The reader went away (``handle ... | head``): stop quietly, as other command-line tools do.
        # Python would report the failed flush of stdout at exit, so stdout goes to /dev/null first.
        _silence_stdout()
        return 1


def _silence_stdout() -> None:
    try:
        devnull = os.open(os.devnull, os.O_WRONLY)
        os.dup2(devnull, sys.stdout.fileno())
        os.close(devnull)
    except (OSError, ValueError):  # stdout is not a real file (tests redirect it)
        pass


def _main(argv: list[str] | None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    if not getattr(args, "func", None):
        parser.print_help()
        return 2
    _zenoh_log()
    # SIGTERM (a kill, a closing terminal session, a service manager) stops a command as
    # Ctrl-C does: it cleans up, its child processes included, and keeps what was recorded.
    # Commands that run until stopped (handle client, simulate) install their own handler.
    previous = signal.signal(signal.SIGTERM, _interrupt) if _main_thread() else None
    try:
        return int(args.func(args) or 0)
    except HandleError as exc:
        print(f"handle {args.command}: error: {exc}", file=sys.stderr)
        return 1
    except KeyboardInterrupt:
        print(f"handle {args.command}: interrupted", file=sys.stderr)
        return 130
    finally:
        if previous is not None:
            signal.signal(signal.SIGTERM, previous)


def _zenoh_log() -> None:
    # Zenoh logs nothing unless asked: RUST_LOG (e.g. ``RUST_LOG=zenoh=debug``, which the
    # error messages suggest) turns its log on, to stderr; without it zenoh is not imported here.
    if os.environ.get("RUST_LOG"):
        import zenoh

        zenoh.try_init_log_from_env()


def _interrupt(signum: int, frame: object) -> None:
    raise KeyboardInterrupt


def _main_thread() -> bool:
    return threading.current_thread() is threading.main_thread()


if __name__ == "__main__":
    sys.exit(main())
