"""``handle session plan | run | table | export``: sessions that follow an experiment protocol.

``plan`` prints the runs a protocol file makes; ``run`` steps through them
with the operator against a running coordinator (:mod:`acq_server.stepper`);
``table`` lists a collected session's runs with their experiment metadata,
notes, labels and verdicts (or only the run folders of one condition, for
the model commands).
"""

from __future__ import annotations

import argparse
import sys
from typing import Any

from acq_common.extras import import_extra


def register(subparsers) -> None:
    from .commands import operator_args

    sess = subparsers.add_parser("session", help="plan, run and list sessions that follow an experiment protocol")
    ssub = sess.add_subparsers(dest="session_command", metavar="ACTION", required=True)
    p = ssub.add_parser("plan", help="show the runs an experiment protocol (TOML) makes")
    p.add_argument("protocol", help="protocol file, or the name of a shipped protocol")
    p.set_defaults(func=cmd_plan)

    p = ssub.add_parser("run", help="step through a protocol's runs with the coordinator: confirm, redo or skip each")
    p.add_argument("protocol", help="protocol file, or the name of a shipped protocol")
    operator_args(p)
    p.add_argument("--yes", action="store_true", help="start and keep every run without asking")
    p.add_argument("--from", dest="start_item", type=int, default=1, help="begin at this plan item (default 1)")
    p.add_argument("--at", default="+0.5s", help="start (and stop) each run this far ahead of now")
    p.set_defaults(func=cmd_run)

    p = ssub.add_parser("table", help="list a collected session's runs: name, task, condition, participant, notes, "
                                      "labels, verdict")
    p.add_argument("folder", help="session folder (with session.json and run-NNN folders)")
    p.add_argument("--condition", action="append", help="only runs of this condition (repeatable)")
    p.add_argument("--task", action="append", help="only runs of this task (repeatable)")
    p.add_argument("--all", action="store_true", help="also runs the operator discarded or redid")
    p.add_argument("--paths", action="store_true", help="print only the run folders, one per line")
    p.add_argument("--csv", help="write the table to this CSV file")
    p.set_defaults(func=cmd_table)

    p = ssub.add_parser("export", help="export a collected session with its experiment (runs, conditions, notes, "
                                       "markers, labels) to NWB and/or BIDS motion")
    p.add_argument("folder", help="session folder")
    p.add_argument("--nwb", help="the NWB file to write (never overwritten)")
    p.add_argument("--bids", help="a BIDS dataset folder to write the tracker and glove data to (new or empty)")
    p.add_argument("--subject-sex", choices=("M", "F", "O", "U"), help="the participant's sex for NWB (default U, unknown)")
    p.add_argument("--subject-age", metavar="DURATION",
                   help="the participant's age for NWB, ISO 8601 (P27Y, or a range P20Y/P30Y; default unknown)")
    p.add_argument("--no-strict", dest="strict", action="store_false", help="export the intact samples of damaged or cut files (default: refuse them)")
    p.set_defaults(func=cmd_export)


def cmd_plan(args: argparse.Namespace) -> int:
    from .experiment import format_plan, load_protocol

    print(format_plan(load_protocol(args.protocol)))
    return 0


class RemoteOperator:
    """The coordinator's operator commands, over Zenoh (what :func:`stepper.step_through` drives)."""

    def __init__(self, args: argparse.Namespace) -> None:
        self.args = args

    def _call(self, op: str, **fields: Any) -> dict[str, Any]:
        from .commands import _call

        return _call(self.args, op, **fields)

    def status(self) -> dict[str, Any]:
        return self._call("status")

    def run_start(self, name: str = "", at_s: float = 0.5, clients=None, meta=None) -> dict[str, Any]:
        return self._call("run_start", name=name, at_s=at_s, clients=clients, meta=meta)

    def run_stop(self, at_s: float = 0.5) -> dict[str, Any]:
        return self._call("run_stop", at_s=at_s)

    def experiment(self, msg: dict[str, Any]) -> dict[str, Any]:
        return self._call("experiment", **msg)

    def note(self, text: str, kind: str = "note") -> dict[str, Any]:
        return self._call("note", text=text, kind=kind)


def cmd_run(args: argparse.Namespace) -> int:
    from .commands import parse_at
    from .experiment import load_protocol
    from .stepper import step_through

    protocol = load_protocol(args.protocol)

    def ask(prompt: str) -> str:
        sys.stdout.write(prompt)
        sys.stdout.flush()
        line = sys.stdin.readline()
        if not line:
            return "q"  # end of input: end the session (an unconfirmed run is never started)
        if not sys.stdin.isatty():
            sys.stdout.write(line if line.strip() else "(Enter)\n")  # answers read from a file show in the log
        return line.rstrip("\n")

    res = step_through(protocol, RemoteOperator(args), ask=ask, out=sys.stdout, auto=args.yes,
                       at_s=parse_at(args.at), start_item=args.start_item)
    return 1 if res.failed else 0


def cmd_table(args: argparse.Namespace) -> int:
    from importers.experiment import session_table

    table = session_table(args.folder, condition=args.condition, task=args.task, kept_only=not args.all)
    if args.paths:
        for path in table["path"]:
            print(path)
        return 0
    if args.csv:
        table.to_csv(args.csv, index=False)
        print(f"wrote {len(table)} run(s) to {args.csv}")
        return 0
    pd = import_extra("pandas", "the run table")

    with pd.option_context("display.max_rows", None, "display.width", 200, "display.max_colwidth", 40):
        shown = table.drop(columns=["path", "start_ns", "stop_ns"])
        print(shown.to_string(index=False) if len(table) else "no runs match")
    return 0


def cmd_export(args: argparse.Namespace) -> int:
    from acq_common.errors import ConfigError

    if not args.nwb and not args.bids:
        raise ConfigError("say where to export: --nwb FILE and/or --bids FOLDER")
    if args.nwb:
        from importers.export_nwb import export_nwb

        print(f"exporting {args.folder} to NWB ...", flush=True)
        print(f"wrote {export_nwb(args.folder, args.nwb, strict=args.strict, sex=args.subject_sex, age=args.subject_age)}")
    if args.bids:
        from importers.export_bids import export_bids

        print(f"exporting {args.folder} to BIDS motion ...", flush=True)
        files = export_bids(args.folder, args.bids, strict=args.strict)
        print(f"wrote {len(files)} files under {args.bids}")
    return 0
