"""Command-line pieces every package's ``register(subparsers)`` shares: the help
formatter, argument types and common flags."""

from __future__ import annotations

import argparse
import os
import textwrap
import threading


class ExamplesFormatter(argparse.HelpFormatter):
    """Wraps each line of a description or epilog on its own, so examples keep their lines."""

    def _fill_text(self, text: str, width: int, indent: str) -> str:
        # never break inside a word: paths such as run-NNN/CLIENT.xml stay whole
        return "\n".join(textwrap.fill(line, width, initial_indent=indent, subsequent_indent=indent,
                                        break_on_hyphens=False, break_long_words=False)
                         if line.strip() else "" for line in text.splitlines())


# -- argument types -------------------------------------------------------------
def positive_float(text: str) -> float:
    try:
        value = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"not a number: {text!r}") from None
    if not 0 < value < float("inf"):
        raise argparse.ArgumentTypeError(f"must be a finite number > 0, not {text}")
    return value


def progress_flag(p: argparse.ArgumentParser) -> None:
    p.add_argument("--progress", action=argparse.BooleanOptionalAction, default=None,
                   help="progress bar on stderr (default: on long files when stderr is a terminal)")


# -- logs and times for people ----------------------------------------------------------
LOG_FORMAT = "%(asctime)s.%(msecs)03d %(levelname)s %(name)s: %(message)s"
LOG_DATEFMT = "%Y-%m-%d %H:%M:%S"


def setup_logging(level: int) -> None:
    """Log lines of the long-running commands: local date and time to the millisecond, level, logger."""
    import logging

    logging.basicConfig(level=level, format=LOG_FORMAT, datefmt=LOG_DATEFMT)


def clock_time(t_ns: int | None) -> str:
    """Unix-epoch nanoseconds as local ``HH:MM:SS.mmm`` (``-`` for none), for messages and logs."""
    import time

    if not t_ns:
        return "-"
    return time.strftime("%H:%M:%S", time.localtime(t_ns / 1e9)) + f".{(t_ns // 1_000_000) % 1000:03d}"


def strict_flag(p: argparse.ArgumentParser) -> None:
    """``--no-strict``: the one spelling, everywhere, for using what is intact in a damaged file."""
    p.add_argument("--no-strict", dest="strict", action="store_false",
                   help="skip damaged or cut-off parts of a recording instead of stopping at the first one; "
                        "what was lost is reported")


def stop_at_end_of_input(stop: threading.Event) -> None:
    """Set ``stop`` when standard input ends (run it in a daemon thread): for ``--exit-with-stdin``."""
    # os.read on the descriptor, not sys.stdin.buffer.read: this daemon thread is still blocked
    # in the read when the interpreter exits, and holding the buffered reader's lock then ends
    # the process with "Fatal Python error: _enter_buffered_busy". A raw read holds no lock.
    while True:
        try:
            if not os.read(0, 4096):  # whatever arrives is ignored; only the end counts
                break
        except OSError:  # stdin closed or unreadable: the same as its end
            break
    stop.set()
