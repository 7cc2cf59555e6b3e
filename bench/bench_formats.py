"""Recording-format throughput: import speed of a large Tekscan recording, and
write speed of every device as a multiple of its real-time rate.

    python -m bench.bench_formats            # >= 100 MB import files, 30 s of data per device
    python -m bench.bench_formats --quick    # >= 10 MB, 5 s: a quick look

Targets: import >= 75,000 frames/s (XML) and >= 800,000 frames/s (MCAP);
writing >= 20x the device's real-time rate. Numbers are printed, never asserted.
"""

from __future__ import annotations

import argparse
import math
import os
import tempfile
import time
from dataclasses import dataclass

import formats
import importers
from acq_synthetic.recordings import SyntheticDevice, synth_blocks, synth_header
from formats.catalog import DEVICES
from formats.frames import FrameBlock

IMPORT_TARGET = {"xml": 75_000, "mcap": 800_000}
WRITE_TARGET_X = 20.0
START_NS = 1_700_000_000_000_000_000
PATTERN_S = 20.0  # seconds of distinct Tekscan signal repeated to fill the import file


@dataclass
class Row:
    what: str
    fmt: str
    value: str
    target: str
    verdict: str


def tekscan_pattern(seconds: float) -> list[FrameBlock]:
    header = synth_header("tekscan")
    dev = SyntheticDevice(header, start_ns=START_NS)
    return [b for b in synth_blocks(dev, seconds, block_s=0.1) if isinstance(b, FrameBlock)]


def write_tekscan(path: str, pattern: list[FrameBlock], repeats: int) -> int:
    """Write ``pattern`` ``repeats`` times, shifted in time and sequence; returns frames."""
    header = synth_header("tekscan")
    n_pat = sum(len(b) for b in pattern)
    period_ns = int(pattern[-1].t_ns[-1] - pattern[0].t_ns[0]) + int(pattern[0].t_ns[1] - pattern[0].t_ns[0])
    with formats.open_writer(path, header) as w:
        for r in range(repeats):
            for b in pattern:
                w.write_block(FrameBlock(b.stream, b.t_ns + r * period_ns, b.seq + r * n_pat, b.values))
    return n_pat * repeats


def make_import_file(folder: str, fmt: str, min_mb: float, pattern: list[FrameBlock]) -> tuple[str, int]:
    """A Tekscan file of at least ``min_mb`` MB: probe the size of one pattern, then scale."""
    probe = os.path.join(folder, f"probe.{fmt}")
    write_tekscan(probe, pattern, 1)
    per = os.path.getsize(probe)
    os.remove(probe)
    repeats = max(1, math.ceil(min_mb * 1e6 * 1.02 / per))
    path = os.path.join(folder, f"tekscan-import.{fmt}")
    frames = write_tekscan(path, pattern, repeats)
    return path, frames


def bench_import(folder: str, min_mb: float) -> list[Row]:
    rows = []
    pattern = tekscan_pattern(PATTERN_S)
    for fmt in ("xml", "mcap"):
        path, frames = make_import_file(folder, fmt, min_mb, pattern)
        size = os.path.getsize(path)
        t0 = time.perf_counter()
        rec = importers.load(path)
        dt = time.perf_counter() - t0
        if len(rec.streams["tekscan/pressure"]) != frames:  # a benchmark of a wrong import is no benchmark
            raise RuntimeError(f"{path}: imported {len(rec.streams['tekscan/pressure'])} of {frames} frames")
        del rec
        fps = frames / dt
        ok = "ok" if fps >= IMPORT_TARGET[fmt] else "BELOW"
        rows.append(Row(f"import tekscan {size / 1e6:.0f} MB, {frames:,} frames", fmt,
                        f"{fps:,.0f} frames/s  {size / 1e6 / dt:,.1f} MB/s  ({dt:.2f} s)",
                        f">= {IMPORT_TARGET[fmt]:,} frames/s", ok))
        os.remove(path)
    return rows


def device_data(device: str, seconds: float) -> tuple[formats.Header, list]:
    header = synth_header(device)
    items = list(synth_blocks(SyntheticDevice(header, start_ns=START_NS), seconds, block_s=0.1))
    return header, items


def time_write(path: str, header, items: list, per_frame: bool) -> float:
    t0 = time.perf_counter()
    with formats.open_writer(path, header) as w:
        for item in items:
            if not isinstance(item, FrameBlock):
                w.add_clock(item)
            elif per_frame:
                for frame in item.frames():
                    w.write(frame)
            else:
                w.write_block(item)
    return time.perf_counter() - t0


def bench_write(folder: str, seconds: float, frame_seconds: float) -> list[Row]:
    rows = []
    for device in DEVICES:
        header, items = device_data(device, seconds)
        _, frame_items = device_data(device, frame_seconds)
        for fmt in ("xml", "mcap"):
            path = os.path.join(folder, f"{device}.{fmt}")
            x_block = seconds / time_write(path, header, items, per_frame=False)
            x_frame = frame_seconds / time_write(path, header, frame_items, per_frame=True)
            ok = "ok" if min(x_block, x_frame) >= WRITE_TARGET_X else "BELOW"
            rows.append(Row(f"write {device}", fmt, f"{x_frame:8,.0f}x real time per frame, "
                            f"{x_block:8,.0f}x in 0.1 s blocks", f">= {WRITE_TARGET_X:.0f}x", ok))
            os.remove(path)
    return rows


def print_table(rows: list[Row]) -> None:
    widths = [max(len(getattr(r, f)) for r in rows) for f in ("what", "fmt", "value", "target")]
    head = ("benchmark", "fmt", "measured", "target")
    print("  ".join(h.ljust(w) for h, w in zip(head, widths)) + "  result")
    print("  ".join("-" * w for w in widths) + "  ------")
    for r in rows:
        cells = (r.what, r.fmt, r.value, r.target)
        print("  ".join(c.ljust(w) for c, w in zip(cells, widths)) + "  " + r.verdict)


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="python -m bench.bench_formats", description=__doc__,
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--quick", action="store_true", help="small files and short recordings")
    p.add_argument("--dir", default=None, help="scratch folder for the files (default: a temporary folder)")
    args = p.parse_args(argv)
    min_mb, seconds, frame_seconds = (10.0, 5.0, 2.0) if args.quick else (100.0, 30.0, 10.0)
    with tempfile.TemporaryDirectory(dir=args.dir, prefix="bench-formats-") as folder:
        rows = bench_import(folder, min_mb)
        rows += bench_write(folder, seconds, frame_seconds)
    print_table(rows)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
