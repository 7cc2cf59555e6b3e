"""``handle synth``: write a synthetic recording of any device."""

from __future__ import annotations

import argparse

from acq_common.cli import ExamplesFormatter, positive_float, progress_flag
from formats.catalog import DEVICES


def register(subparsers: argparse._SubParsersAction) -> None:
    """Add ``handle synth`` to the ``handle`` dispatcher."""
    _add_synth(subparsers)


# -- synth ----------------------------------------------------------------------
def _add_synth(sub) -> None:
    p = sub.add_parser(
        "synth", help="write a realistic synthetic recording of any device",
        description="Write a synthetic recording of DEVICE with the signals the simulators use "
                    "(grasp cycles, hand flexion, moving trackers, touches), at the device's nominal "
                    "rate from the stream catalog. Without --realtime the file is written as fast as "
                    "possible with time stamps starting now; with --realtime samples are produced and "
                    "written as their time comes, stamped on the wall clock, as a live client would "
                    "(one status line a second on stdout; Ctrl-C stops and closes the file).",
        epilog="examples:\n  handle synth tekscan --seconds 60 --out grip.mcap\n"
               "  handle synth polhemus --seconds 10 --out tracker.xml --realtime",
        formatter_class=ExamplesFormatter)
    p.add_argument("device", metavar="DEVICE", choices=DEVICES, help=f"one of: {', '.join(DEVICES)}")
    p.add_argument("--seconds", type=positive_float, required=True, help="duration of the recording")
    p.add_argument("--out", required=True, metavar="FILE", help="output file (.xml or .mcap)")
    p.add_argument("--realtime", action="store_true", help="produce samples at the device rate, wall-clock stamped")
    p.add_argument("--rate", type=positive_float, metavar="HZ", help="sample rate (default: the catalog's nominal rate)")
    p.add_argument("--seed", type=int, default=0, help="seed of the synthetic signals (default 0)")
    p.add_argument("--client-id", default="", help="client id written in the header (default synth-DEVICE)")
    p.add_argument("--force", action="store_true", help="replace FILE if it exists")
    progress_flag(p)
    p.set_defaults(func=_cmd_synth, parser=p)


def _cmd_synth(args) -> int:
    from acq_common.errors import UnknownFormatError
    from acq_synthetic.recordings import synthesize
    from formats import format_for_suffix

    try:
        format_for_suffix(args.out)
    except UnknownFormatError as exc:
        args.parser.error(str(exc))
    n = synthesize(args.device, args.out, seconds=args.seconds, rate_hz=args.rate, seed=args.seed,
                   realtime=args.realtime, client_id=args.client_id, force=args.force, progress=args.progress)
    print(f"wrote {args.out}: {n} samples of {args.device}", flush=True)
    return 0
