"""``handle convert | inspect | validate``: the recording-file commands.

Exit codes: 0 ok, 1 error (bad or damaged file, failed validation), 2 usage.
Heavy imports happen inside the handlers so ``handle --help`` stays fast.
"""

from __future__ import annotations

import argparse
import os
import sys

from acq_common.cli import ExamplesFormatter, progress_flag, strict_flag

TARGETS = ("xml", "mcap", "csv", "parquet", "xdf", "mp4")  # mp4: a camera recording's video (importers/video.py)
STRICT_HINT = "(--no-strict imports what is intact and reports what was lost)"


def register(subparsers: argparse._SubParsersAction) -> None:
    """Add the formats commands to the ``handle`` dispatcher."""
    _add_convert(subparsers)
    _add_inspect(subparsers)
    _add_validate(subparsers)


# -- convert --------------------------------------------------------------------
def _add_convert(sub) -> None:
    p = sub.add_parser(
        "convert", help="convert a recording: XML <-> MCAP, to CSV / Parquet tables, or to and from XDF",
        description="Convert a recording between XML and MCAP, or export it to tables. The input format is "
                    "recognised by content; the output format by --to or the output suffix (.xml, .mcap, "
                    ".csv, .parquet). A CSV or Parquet output is one table that pandas reads directly "
                    "(columns stream, t_ns, seq and the channels); the header, clock records and footer "
                    "are the Parquet file's own metadata, or FILE.csv.meta.json beside a CSV, and "
                    "importers.load reads either back. The file is streamed block by block, so its size "
                    "does not matter. An .xdf output (the Lab Streaming Layer's format) takes one recording or a "
                    "whole run folder, every client's streams and events in one file; an .xdf input becomes a "
                    "recording of the lsl device (.mcap and .xml) in the folder OUT (docs/lsl.md).",
        epilog="examples:\n  handle convert run-001/glove.xml glove.mcap\n"
               "  handle convert s1/run-001 run1.xdf                  (every client of the run, for LSL tools)\n"
               "  handle convert labrecorder.xdf imported/             (an XDF file as a handle recording)\n"
               "  handle convert glove.mcap glove.parquet\n"
               "  handle convert glove.mcap glove.csv\n"
               "  handle convert cut.xml fixed.mcap --no-strict\n"
               "  handle convert study/ tables/ --to parquet            (every session, every core)\n"
               "  handle convert s1/ s2/ out/ --to xml --scheduler tcp://cluster:8786",
        formatter_class=ExamplesFormatter)
    p.add_argument("input", metavar="IN", nargs="+",
                   help="recording to read (.xml or .mcap, detected by content); several recordings, session "
                        "folders or folders of sessions convert a whole dataset into the folder OUT")
    p.add_argument("output", metavar="OUT", help="file to write (a dataset: the folder to write into)")
    p.add_argument("--to", choices=TARGETS, help="output format (default: from the suffix of OUT; "
                                                 "required for a dataset)")
    p.add_argument("--force", action="store_true", help="replace OUT (a dataset: each output) if it exists")
    p.add_argument("--workers", type=int, metavar="N",
                   help="processes for a dataset (default: one per core; 1 converts one file at a time)")
    p.add_argument("--scheduler", metavar="ADDR",
                   help="run a dataset's conversions on the Dask cluster of this scheduler (tcp://HOST:8786)")
    strict_flag(p)
    progress_flag(p)
    p.set_defaults(func=_cmd_convert, parser=p)


def target_format(output: str, to: str | None) -> str:
    """Output format from ``--to`` or the suffix of ``output``; ``None`` if it cannot tell."""
    if to:
        return to
    suffix = os.path.splitext(os.path.normpath(output))[1].lower().lstrip(".")
    return suffix if suffix in TARGETS else ""


def _cmd_convert(args) -> int:
    from formats.export import csv_meta_path
    from importers.convert import convert
    from importers.xdf_cli import convert_xdf, wants_xdf

    if wants_xdf(args):
        return convert_xdf(args)
    if len(args.input) > 1 or os.path.isdir(args.input[0]):
        return _cmd_convert_dataset(args)
    args.input = args.input[0]
    fmt = target_format(args.output, args.to)
    if not fmt:
        args.parser.error(f"cannot tell the output format from {args.output!r}: use --to {{{','.join(TARGETS)}}} "
                          "or a .xml/.mcap/.csv/.parquet/.mp4 suffix")
    if fmt == "mp4":
        return _cmd_convert_video(args)
    result = _run_strict(args, lambda: convert(args.input, args.output, fmt, strict=args.strict,
                                               force=args.force, progress=args.progress))
    if result is None:
        return 1
    _report_problems(args.input, result.problems)
    extra = f" (metadata in {csv_meta_path(args.output)})" if fmt == "csv" else ""
    print(f"wrote {args.output} ({fmt}): {result.samples} samples in {len(result.counts)} stream(s) "
          f"from {args.input}{extra}")
    return 0


def _cmd_convert_video(args) -> int:
    from importers.video import export_mp4

    r = export_mp4(args.input, args.output, force=args.force)
    print(f"wrote {r.output} (mp4): {r.frames} frames of {r.stream} from {args.input}; "
          f"each frame's t_ns in {r.sidecar}")
    return 0


def _cmd_convert_dataset(args) -> int:
    import time

    from acq_common.errors import FormatError
    from importers.batch import convert_many, default_workers, find_recordings

    if not args.to:
        args.parser.error("converting several recordings or a folder needs --to {" + ",".join(TARGETS) + "}")
    if args.workers is not None and args.workers < 1:
        args.parser.error(f"--workers must be at least 1, not {args.workers}")
    try:
        jobs = find_recordings(args.input)
        t0 = time.monotonic()
        outcomes = convert_many(jobs, args.output, args.to, strict=args.strict, force=args.force,
                                workers=args.workers, scheduler=args.scheduler, progress=args.progress)
    except FormatError as exc:
        print(f"handle convert: error: {exc}", file=sys.stderr)
        return 1
    failed = 0
    for o in outcomes:
        if o.ok:
            _report_problems(o.job.src, o.problems)
            print(f"wrote {o.output} ({args.to}): {o.samples} samples from {o.job.src}")
        else:
            failed += 1
            print(f"handle convert: error: {o.error}", file=sys.stderr)
    where = f"on the Dask cluster at {args.scheduler}" if args.scheduler else \
        f"with {min(args.workers or default_workers(), len(jobs))} process(es)"
    done = len(outcomes) - failed
    print(f"converted {done} of {len(outcomes)} recordings to {args.to} in {args.output} "
          f"{where} in {time.monotonic() - t0:.1f} s" + (f"; {failed} FAILED" if failed else ""))
    if args.strict and any(o.damaged for o in outcomes):
        print(f"handle convert: {STRICT_HINT}", file=sys.stderr)
    return 1 if failed else 0


# -- inspect --------------------------------------------------------------------
def _add_inspect(sub) -> None:
    p = sub.add_parser(
        "inspect", formatter_class=ExamplesFormatter, help="summarise a recording: streams, counts, rates, drops, clock records, problems",
        description="Read a recording (XML or MCAP, by content) and print its device and ids, every stream's "
                    "sample count, time span, effective rate and sequence gaps (drops), the driver's "
                    "drop and parse-error counts, the clock records, how the file was closed, and any damage.")
    p.add_argument("file", metavar="FILE", help="recording to inspect")
    p.add_argument("--json", action="store_true", help="print one JSON object instead of text")
    strict_flag(p)
    progress_flag(p)
    p.set_defaults(func=_cmd_inspect, parser=p)


def _cmd_inspect(args) -> int:
    import json

    from importers.summary import format_report, inspect_file

    report = _run_strict(args, lambda: inspect_file(args.file, strict=args.strict, progress=args.progress))
    if report is None:
        return 1
    print(json.dumps(report, indent=2) if args.json else format_report(report))
    return 0


# -- validate -------------------------------------------------------------------
def _add_validate(sub) -> None:
    p = sub.add_parser(
        "validate", formatter_class=ExamplesFormatter, help="check a recording file's structure (XSD for XML, CRCs and structure for MCAP)",
        description="Check a recording without importing it: XML against formats/xml/recording.xsd, MCAP "
                    "records, CRCs, indexes and summary. Prints 'valid' and exits 0, or lists every "
                    "problem and exits 1.")
    p.add_argument("file", metavar="FILE", help="recording to check (.xml or .mcap, detected by content)")
    p.set_defaults(func=_cmd_validate, parser=p)


def _cmd_validate(args) -> int:
    from formats import detect_format, validate

    fmt = detect_format(args.file)
    problems = validate(args.file)
    if not problems:
        print(f"{args.file}: valid {fmt} recording")
        return 0
    for line in problems:
        print(line if line.startswith(args.file) else f"{args.file}: {line}", file=sys.stderr)
    print(f"{args.file}: NOT valid ({len(problems)} problem{'s' if len(problems) != 1 else ''})", file=sys.stderr)
    return 1


# -- shared ---------------------------------------------------------------------
def _run_strict(args, action):
    """Run ``action``; on damage print the reader's message unchanged, then (strict mode)
    the --no-strict hint, and return ``None``."""
    from acq_common.errors import CorruptRecordingError

    try:
        return action()
    except CorruptRecordingError as exc:
        print(f"handle {args.command}: error: {exc}", file=sys.stderr)
        if args.strict:
            print(f"handle {args.command}: {STRICT_HINT}", file=sys.stderr)
        return None


def _report_problems(path: str, problems: list[str]) -> None:
    for line in problems:
        print(f"{path}: warning: {line}", file=sys.stderr)
    if problems:
        print(f"{path}: {len(problems)} damaged part(s) skipped", file=sys.stderr)
