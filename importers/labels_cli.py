"""``handle label add | edit | remove | list``: post-hoc labelled intervals on a collected session.

Times are seconds from the run's scheduled start (coordinator clock, from
``session.json``); the labels go into ``run-NNN/labels.json`` with who made
them and when (:mod:`importers.labels`). No recording is touched.
"""

from __future__ import annotations

import argparse


def register(subparsers) -> None:
    lab = subparsers.add_parser("label", help="add, edit, remove or list labelled intervals of a collected session's "
                                              "runs (the recordings are not touched)")
    lsub = lab.add_subparsers(dest="label_command", metavar="ACTION", required=True)

    p = lsub.add_parser("add", help="label an interval of a run")
    _common(p)
    p.add_argument("label", help="the label (letters, digits, _ . -), e.g. P3 or slip")
    p.add_argument("--from", dest="start", type=float, required=True, help="start, seconds from the run's start")
    p.add_argument("--to", dest="end", type=float, required=True, help="end, seconds from the run's start")
    p.add_argument("--note", default="", help="a note kept with the label")
    p.set_defaults(func=cmd_add)

    p = lsub.add_parser("edit", help="change a label's name, interval or note (the old version is kept in the history)")
    _common(p)
    p.add_argument("id", type=int, help="the label's id (see 'handle label list')")
    p.add_argument("--label", help="new label")
    p.add_argument("--from", dest="start", type=float, help="new start, seconds from the run's start")
    p.add_argument("--to", dest="end", type=float, help="new end, seconds from the run's start")
    p.add_argument("--note", help="new note")
    p.set_defaults(func=cmd_edit)

    p = lsub.add_parser("remove", help="remove a label (it stays in the history with the reason)")
    _common(p)
    p.add_argument("id", type=int, help="the label's id")
    p.add_argument("--reason", default="", help="why it is removed")
    p.set_defaults(func=cmd_remove)

    p = lsub.add_parser("list", help="list the labels of a session's runs")
    p.add_argument("session", help="session folder")
    p.add_argument("--run", type=int, help="only this run")
    p.set_defaults(func=cmd_list)


def _common(p: argparse.ArgumentParser) -> None:
    p.add_argument("session", help="session folder (with session.json and run-NNN folders)")
    p.add_argument("--run", type=int, required=True, help="run number")
    p.add_argument("--by", help="who labels (default: the login name)")


def _run_start(session: str, run: int) -> int:
    from acq_common.errors import LabelError

    from .experiment import run_infos

    info = run_infos(session).get(run)
    if info is None:
        raise LabelError(f"{session}: no run {run}")
    if info.start_ns is None:
        raise LabelError(f"{session}: run {run} has no start time in session.json, so seconds from its start "
                         "cannot be placed on the coordinator clock")
    return info.start_ns


def _at(start_ns: int, seconds: float) -> int:
    return start_ns + int(round(seconds * 1e9))


def _ns(start_ns: int, seconds: float | None) -> int | None:
    return None if seconds is None else _at(start_ns, seconds)


def cmd_add(args: argparse.Namespace) -> int:
    from .labels import add_label, labels_path

    t0 = _run_start(args.session, args.run)
    lab = add_label(args.session, args.run, args.label, _at(t0, args.start), _at(t0, args.end), note=args.note,
                    by=args.by)
    print(f"label {lab.id} {lab.label!r} {args.start:g}..{args.end:g} s added to run {args.run} "
          f"({labels_path(args.session, args.run)})")
    return 0


def cmd_edit(args: argparse.Namespace) -> int:
    from .labels import edit_label

    t0 = _run_start(args.session, args.run)
    lab = edit_label(args.session, args.run, args.id, label=args.label, start_ns=_ns(t0, args.start),
                     end_ns=_ns(t0, args.end), note=args.note, by=args.by)
    print(f"label {lab.id} of run {args.run} is now {lab.label!r} {(lab.start_ns - t0) / 1e9:g}.."
          f"{(lab.end_ns - t0) / 1e9:g} s")
    return 0


def cmd_remove(args: argparse.Namespace) -> int:
    from .labels import remove_label

    lab = remove_label(args.session, args.run, args.id, by=args.by, reason=args.reason)
    print(f"label {lab.id} {lab.label!r} removed from run {args.run}")
    return 0


def cmd_list(args: argparse.Namespace) -> int:
    from .experiment import run_infos

    infos = run_infos(args.session)
    shown = 0
    for number, info in infos.items():
        if args.run is not None and number != args.run:
            continue
        t0 = info.start_ns or 0
        for lab in info.labels:
            print(f"run {number:>3}  {lab.id:>3}  {lab.label:<16} {(lab.start_ns - t0) / 1e9:9.3f} "
                  f"{(lab.end_ns - t0) / 1e9:9.3f} s  by {lab.by}" + (f"  ({lab.note})" if lab.note else ""))
            shown += 1
    if not shown:
        print("no labels")
    return 0
