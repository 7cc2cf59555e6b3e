"""``handle convert`` to and from XDF (importers/xdf.py): a run folder or a recording to
``out.xdf``, or ``rec.xdf`` to a folder holding its handle recording."""

from __future__ import annotations

import argparse
import os

XDF = "xdf"


def wants_xdf(args: argparse.Namespace) -> bool:
    """Whether this conversion reads or writes XDF (``--to xdf``, an ``.xdf`` output or input)."""
    ins = list(args.input)
    return (args.to == XDF or os.fspath(args.output).lower().endswith(".xdf")
            or (len(ins) == 1 and os.fspath(ins[0]).lower().endswith(".xdf")))


def convert_xdf(args: argparse.Namespace) -> int:
    """Run the XDF conversion the arguments ask for and print what it wrote."""
    from .xdf import export_xdf, import_xdf

    if len(args.input) != 1:
        args.parser.error("an XDF conversion takes one input: a recording, a run folder, or an .xdf file")
    src = args.input[0]
    if src.lower().endswith(".xdf"):
        if os.path.splitext(args.output)[1] and not os.path.isdir(args.output):
            args.parser.error(f"reading {src}: give the folder to write its recording into, not {args.output!r}")
        result = import_xdf(src, args.output, force=args.force)
        for name, n in result.counts.items():
            print(f"  {name}: {n} samples")
        for why in result.skipped:
            print(f"  skipped {why}")
        print(f"wrote {', '.join(result.outputs)} from {src}")
        return 0
    result = export_xdf(src, args.output, force=args.force)
    for name, n in result.counts.items():
        print(f"  {name}: {n} samples")
    print(f"wrote {args.output} (xdf): {sum(result.counts.values())} samples in {len(result.counts)} stream(s) "
          f"from {src}")
    return 0
