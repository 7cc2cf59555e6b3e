"""``handle annotate ACTION``: annotators' labels on a collected session, their exports and their agreement.

Actions: ``add`` (a label from the dictionary, with its annotator),
``dictionary`` (check and show a label dictionary), ``export`` (plain text or
XML) and ``agreement`` (Cohen's kappa and interval overlap per run and pair of
annotators). Labels are stored as ``handle label`` stores them
(``run-NNN/labels.json``, :mod:`importers.labels`); no recording is touched.

A first argument that is not an action goes to the group's default action
:data:`DEFAULT_ACTION` when one is registered, so ``handle annotate SESSION_DIR
--http HOST:PORT`` is ``handle annotate serve SESSION_DIR --http HOST:PORT``.
"""

from __future__ import annotations

import argparse
import json
import sys

from acq_common.cli import ExamplesFormatter

DEFAULT_ACTION = "serve"
TOOL = "handle annotate"


class ActionChoices(dict):
    """The actions of a group; a name that is not one is taken as the default action's first argument."""

    def __contains__(self, name: object) -> bool:
        return dict.__contains__(self, name) or dict.__contains__(self, DEFAULT_ACTION)


class DefaultActionParsers(argparse._SubParsersAction):
    """Subcommands where an unknown first word is the first argument of :data:`DEFAULT_ACTION`."""

    def __init__(self, *args, **kwargs) -> None:
        super().__init__(*args, **kwargs)
        self._name_parser_map = self.choices = ActionChoices()

    def __call__(self, parser, namespace, values, option_string=None) -> None:
        if values and not dict.__contains__(self._name_parser_map, values[0]):
            values = [DEFAULT_ACTION, *values]
        super().__call__(parser, namespace, values, option_string)


def register(subparsers) -> None:
    p = subparsers.add_parser(
        "annotate", formatter_class=ExamplesFormatter,
        help="annotators' labels of a collected session: add them from a dictionary, export them as text or "
             "XML, and measure the annotators' agreement",
        description="Label what the hand did in a collected session's runs, per annotator, with the labels of a "
                    "dictionary (default: the grasp primitives and in-hand manipulation categories); export the "
                    "labels as plain text or XML; compare annotators (Cohen's kappa on a frame grid and "
                    "per-label interval overlap). The recordings are not touched.",
        epilog="examples:\n  handle annotate add pilot-01 --run 3 --annotator alice --key 3 --from 1.2 --to 2.5\n"
               "  handle annotate add pilot-01 --run 3 --annotator bob --label Primitive_3 --from 1.3 --to 2.4\n"
               "  handle annotate add pilot-01 --run 3 --annotator bob --label slip --at 2.0\n"
               "  handle annotate agreement pilot-01 --grid 0.04\n"
               "  handle annotate export pilot-01 --format xml --out labels.xml\n"
               "  handle annotate dictionary --dictionary lab-labels.toml")
    sub = p.add_subparsers(dest="annotate_command", metavar="ACTION", required=True, action=DefaultActionParsers)
    _add_add(sub)
    _add_dictionary(sub)
    _add_export(sub)
    _add_agreement(sub)


def _dictionary_arg(p: argparse.ArgumentParser) -> None:
    p.add_argument("--dictionary", metavar="FILE",
                   help="label dictionary (TOML or JSON; default: the shipped grasp primitives and in-hand "
                        "manipulation categories)")


def _add_add(sub) -> None:
    p = sub.add_parser("add", help="add one annotator's label to a run (an interval, or an instant with --at)")
    p.add_argument("session", help="session folder (with session.json and run-NNN folders)")
    p.add_argument("--run", type=int, required=True, help="run number")
    p.add_argument("--annotator", required=True, help="who labels (kept with the label)")
    which = p.add_mutually_exclusive_group(required=True)
    which.add_argument("--label", help="the label, by its name in the dictionary")
    which.add_argument("--key", help="the label, by its keyboard shortcut in the dictionary")
    p.add_argument("--from", dest="start", type=float, help="start, seconds from the run's start")
    p.add_argument("--to", dest="end", type=float, help="end, seconds from the run's start")
    p.add_argument("--at", type=float, help="an instant, seconds from the run's start")
    p.add_argument("--note", default="", help="a note kept with the label")
    _dictionary_arg(p)
    p.set_defaults(func=cmd_add)


def _add_dictionary(sub) -> None:
    p = sub.add_parser("dictionary", help="check a label dictionary and show its labels and keys")
    _dictionary_arg(p)
    p.add_argument("--json", action="store_true", help="print it as JSON")
    p.set_defaults(func=cmd_dictionary)


def _add_export(sub) -> None:
    p = sub.add_parser("export", help="write a session's labels as plain text or XML")
    p.add_argument("session", help="session folder")
    p.add_argument("--format", choices=("text", "xml"), default="text", help="output format (default text)")
    p.add_argument("--annotator", action="append", help="only this annotator's labels (repeatable)")
    p.add_argument("--run", type=int, help="only this run")
    p.add_argument("--out", metavar="FILE", help="file to write (default: standard output); never overwritten")
    p.set_defaults(func=cmd_export)


def _add_agreement(sub) -> None:
    from .agreement import DEFAULT_GRID_S

    p = sub.add_parser("agreement", help="annotators' agreement per run: Cohen's kappa on a frame grid and "
                                         "per-label interval overlap")
    p.add_argument("session", help="session folder")
    p.add_argument("--grid", type=float, default=DEFAULT_GRID_S, metavar="SECONDS",
                   help=f"grid step in seconds (default {DEFAULT_GRID_S:.6g}, a 30 frame/s video's frame period)")
    p.add_argument("--frames-of", metavar="CLIENT",
                   help="take each run's grid step from this client's recording (its median sample period, e.g. "
                        "a camera's frame period) instead of --grid")
    p.add_argument("--annotator", action="append", help="compare only these annotators (repeatable)")
    p.add_argument("--run", type=int, help="only this run")
    p.add_argument("--json", action="store_true", help="print the table as JSON")
    p.set_defaults(func=cmd_agreement)


def _interval(args: argparse.Namespace, kind: str) -> tuple[float, float]:
    from acq_common.errors import LabelError

    if args.at is not None:
        if args.start is not None or args.end is not None:
            raise LabelError("give either --at (an instant) or --from and --to (an interval), not both")
        return args.at, args.at
    if args.start is None or args.end is None:
        raise LabelError(f"an {kind} label needs --from and --to" if kind == "interval"
                         else "give --at, or --from and --to")
    return args.start, args.end


def add_annotation(session: str, run: int, dictionary, *, label: str | None = None, key: str | None = None,
                   start_ns: int, end_ns: int, annotator: str, note: str = ""):
    """Store one annotator's label from ``dictionary`` (by ``label`` name or shortcut ``key``) in a run.

    ``start_ns`` and ``end_ns`` count from the run's scheduled start (equal: an
    instant). What ``handle annotate add`` and the annotation page both store with;
    returns the stored :class:`importers.labels.Label`.
    """
    from acq_common.errors import LabelError

    from .labels import add_label
    from .labels_cli import _run_start

    entry = dictionary.by_key(key) if key is not None else dictionary.get(label)
    if entry is None:
        which = f"the key {key!r}" if key is not None else repr(label)
        raise LabelError(f"{which} is not in the dictionary {dictionary.source} "
                         f"(labels: {', '.join(dictionary.names())})")
    if entry.kind == "instant" and start_ns != end_ns:
        raise LabelError(f"{entry.name} is an instant label: give --at")
    t0 = _run_start(session, run)
    return add_label(session, run, entry.name, t0 + int(start_ns), t0 + int(end_ns),
                     note=note, by=annotator, tool=TOOL)


def cmd_add(args: argparse.Namespace) -> int:
    from .label_dictionary import load_dictionary
    from .labels import labels_path

    dictionary = load_dictionary(args.dictionary)
    entry = dictionary.by_key(args.key) if args.key is not None else dictionary.get(args.label)
    start, end = _interval(args, entry.kind if entry is not None else "interval")
    lab = add_annotation(args.session, args.run, dictionary, label=args.label, key=args.key,
                         start_ns=round(start * 1e9), end_ns=round(end * 1e9), annotator=args.annotator,
                         note=args.note)
    span = f"at {start:g} s" if lab.instant else f"{start:g}..{end:g} s"
    print(f"label {lab.id} {lab.label!r} {span} by {lab.by} added to run {args.run} "
          f"({labels_path(args.session, args.run)})")
    return 0


def cmd_dictionary(args: argparse.Namespace) -> int:
    from .label_dictionary import load_dictionary

    d = load_dictionary(args.dictionary)
    if args.json:
        print(json.dumps(d.to_json(), indent=1))
        return 0
    print(f"{d.source}: {len(d.entries)} labels")
    for e in d.entries:
        print(f"  {e.key}  {e.name:<26} {e.kind:<8} {e.group + ': ' if e.group else ''}{e.description}")
    return 0


def cmd_export(args: argparse.Namespace) -> int:
    import os

    from acq_common.errors import LabelError

    from .label_export import export_labels

    text = export_labels(args.session, args.format, annotators=args.annotator, run=args.run)
    if not args.out:
        sys.stdout.write(text)
        return 0
    if os.path.exists(args.out):
        raise LabelError(f"{args.out}: already exists; an export never overwrites a file")
    with open(args.out, "w", encoding="utf-8") as f:
        f.write(text)
    print(f"wrote {args.out} ({args.format})")
    return 0


def cmd_agreement(args: argparse.Namespace) -> int:
    from .agreement import format_table, session_agreement

    rows = session_agreement(args.session, grid_s=args.grid, run=args.run, annotators=args.annotator,
                             frames_of=args.frames_of)
    if args.json:
        print(json.dumps({"pairs": [r.to_json() for r in rows]}, indent=1))
    else:
        sys.stdout.write(format_table(rows))
    return 0
