"""``handle audit DIR``: print the coordinator's audit log of a session (or of every session of a data folder)."""

from __future__ import annotations

import argparse
import json


def register(subparsers) -> None:
    from acq_common.cli import ExamplesFormatter

    p = subparsers.add_parser(
        "audit", formatter_class=ExamplesFormatter, help="print the coordinator's audit log (who did what, refusals)",
        description="Print DIR/audit.jsonl of a session folder (or the logs of every session of a data folder): "
                    "every operator command with who gave it and the reply, the sessions the coordinator's router "
                    "admitted, and the refusals the coordinator saw. See docs/security.md.",
        epilog="examples:\n  handle audit data/20260101-093000\n  handle audit data --json")
    p.add_argument("dir", help="a session folder (DATA/SESSION) or the coordinator's data folder")
    p.add_argument("--json", action="store_true", help="print the events as JSON lines, as stored")
    p.set_defaults(func=cmd_audit)


def cmd_audit(args: argparse.Namespace) -> int:
    from acq_common.errors import SessionError

    from .audit import describe, find, read
    from .commands import _out

    paths = find(args.dir)
    if not paths:
        raise SessionError(f"no audit log in {args.dir} (a coordinator writes SESSION/audit.jsonl)")
    for path in paths:
        if len(paths) > 1:
            _out(f"# {path}")
        for ev in read(path):
            _out(json.dumps(ev, separators=(",", ":")) if args.json else describe(ev))
    return 0
