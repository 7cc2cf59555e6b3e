"""Import side by side: the same Tekscan frames as MCAP, XML and XDF, imported in one run by
our importers and by pyxdf, with where the time goes and how far from memory bandwidth.

    python -m bench.bench_import                 # ~100 MB of frames (about 250,000 frames)
    python -m bench.bench_import --frames 50000  # a quick look

XDF is written by the project's XDF writer (formats/xdf: FileHeader, StreamHeader,
Samples with an 8-byte timestamp per sample, StreamFooter). XDF has no unsigned 8-bit channel format, so the
bytes are stored as ``int8`` (the same bytes; pyxdf's array is viewed as uint8 to
compare). Every import is checked against the frames written before it is timed.

Targets (issue 18): MCAP >= 5x pyxdf, XML >= 1x pyxdf, frames per second.
Where the time goes: each import is profiled once (cProfile, by function, this thread
only: the MCAP reader decompresses and checks CRCs in worker threads, seen here as
waiting), and the time is put in buckets: checksums, decompression, copies, file
reading, parsing. A separate line times the CRC-32 pass the MCAP file needs, another
the steps of an MCAP load done in one thread (what the worker threads share).
Memory bandwidth: a large ``np.copyto`` on this machine, against the bytes of frames
each importer delivers per second. Prints numbers; asserts nothing.
"""

from __future__ import annotations

import argparse
import cProfile
import os
import pstats
import tempfile
import time

import numpy as np
import zstandard

import importers
from bench.bench_formats import tekscan_pattern, write_tekscan
from formats.catalog import TEKSCAN_ELEMENTS
from formats.crc import crc32
from formats.mcap.chunks import split_records
from formats.mcap.reader import McapReader
from formats.memory import empty_array

STREAM = "tekscan/pressure"
TARGET_X = {"mcap": 5.0, "xml": 1.0}


# -- XDF (the container format pyxdf reads) --------------------------------------------
def write_xdf(path: str, t_ns: np.ndarray, values: np.ndarray, rate_hz: float) -> None:
    """One int8 stream of ``values`` (n, channels) with per-sample timestamps (seconds), by the
    project's XDF writer (formats/xdf)."""
    from formats.xdf import XdfStream, XdfWriter

    width = values.shape[1]
    with XdfWriter(path) as w:
        sid = w.add_stream(XdfStream("tekscan", "Pressure", "int8", [{"label": f"e{i}"} for i in range(width)],
                                     rate_hz, source_id="grip"))
        w.write_numeric(sid, t_ns.astype(np.float64) / 1e9, values.view(np.int8))


# -- the imports ------------------------------------------------------------------------
def load_ours(path: str):
    rec = importers.load(path)
    s = rec.streams[STREAM]
    return s.t_ns, s.values


def load_pyxdf(path: str, fast: bool):
    import logging

    import pyxdf

    logging.getLogger("pyxdf").setLevel(logging.ERROR)  # "segments and clock-segments differ": no clock offsets here
    streams, _ = pyxdf.load_xdf(path, synchronize_clocks=not fast, dejitter_timestamps=not fast)
    s = streams[0]
    return s["time_stamps"], s["time_series"]


def check(fmt: str, got, t_ns: np.ndarray, values: np.ndarray) -> None:
    t, v = got
    if fmt == "xdf":
        v = np.asarray(v).view(np.uint8)
        ok = v.shape == values.shape and np.array_equal(v, values) and np.allclose(t, t_ns / 1e9, atol=1e-6, rtol=0)
    else:
        ok = np.array_equal(t, t_ns) and np.array_equal(v, values)
    if not ok:
        raise RuntimeError(f"{fmt}: the import does not give back the frames written")


def best_interleaved(fns: dict, repeats: int) -> tuple[dict[str, float], dict[str, float]]:
    """Best wall time and best CPU time (all threads of the process) of each import, the imports
    taking turns (a shared machine's load hits all alike; CPU time is less disturbed by it)."""
    best = dict.fromkeys(fns, float("inf"))
    cpu = dict.fromkeys(fns, float("inf"))
    for _ in range(repeats):
        for name, fn in fns.items():
            c0, t0 = time.process_time(), time.perf_counter()
            out = fn()
            best[name] = min(best[name], time.perf_counter() - t0)
            cpu[name] = min(cpu[name], time.process_time() - c0)
            del out
    return best, cpu


BUCKETS = (
    ("checksums", ("crc32",)),
    ("decompression", ("zstd", "lz4", "decompress")),
    ("waiting for decompression threads", ("acquire", "'wait'", ".wait", "result")),
    ("copies/concatenate", ("concatenate", "copyto", "tobytes", "join", "copy", "_empty", "empty", "frombuffer",
                            "ascontiguousarray", "astype", "reshape")),
    ("file reading", ("'read'", "readinto", "mmap", "io.open", "fromfile")),
)


def where_time_goes(fn) -> tuple[dict[str, float], list[tuple[str, float]]]:
    """cProfile self time of ``fn`` (this thread) by bucket, the rest being parsing/decoding; and the top functions."""
    prof = cProfile.Profile()
    prof.enable()
    fn()
    prof.disable()
    stats = pstats.Stats(prof).stats
    out = {b: 0.0 for b, _ in BUCKETS} | {"parsing/decoding": 0.0}
    top = []
    for (file, line, name), (_, _, tottime, _, _) in stats.items():
        key = f"{os.path.basename(file)}:{name}".lower()
        top.append((f"{os.path.basename(file)}:{line}:{name}" if file != "~" else name, tottime))
        for bucket, words in BUCKETS:
            if any(w in key for w in words):
                out[bucket] += tottime
                break
        else:
            out["parsing/decoding"] += tottime
    return out, sorted(top, key=lambda kv: -kv[1])[:4]


def crc_passes(path: str, repeats: int) -> dict[str, float]:
    """Seconds of one CRC-32 pass over the file's bytes: zlib's, and the one the readers use."""
    import zlib

    from formats.crc import crc32

    with open(path, "rb") as f:
        data = f.read()
    out = {}
    for name, fn in (("zlib.crc32", zlib.crc32), (f"{crc32.__module__}.crc32", crc32)):
        best = float("inf")
        for _ in range(repeats):
            t0 = time.perf_counter()
            fn(data)
            best = min(best, time.perf_counter() - t0)
        out[name] = best
    return out


def mcap_phases(path: str) -> dict[str, float]:
    """CPU seconds of each step of an MCAP load done in one thread, chunk by chunk: what the
    reader's worker threads share (reading the compressed bytes, zstd, the chunk CRC-32,
    the record checks, copying times and values into fresh output arrays)."""
    reader = McapReader(path)
    try:
        stats = reader.scan.statistics
        out = {cid: empty_array((stats.channel_message_counts.get(cid, 0), TEKSCAN_ELEMENTS), np.uint8)
               for cid in reader._streams}
        times = {cid: empty_array((len(v),), np.int64) for cid, v in out.items()}
        filled = dict.fromkeys(out, 0)
        spent = dict.fromkeys(("read", "zstd", "crc", "record checks", "copies"), 0.0)
        for entry in reader.scan.chunks:
            start, end = entry.head.records
            t0 = time.process_time()
            raw = os.pread(reader._file.fileno(), end - start, start)
            t1 = time.process_time()
            data = zstandard.ZstdDecompressor().decompress(raw, max_output_size=entry.head.uncompressed_size)
            t2 = time.process_time()
            crc32(data)
            t3 = time.process_time()
            parts = split_records(data, reader._streams)
            t4 = time.process_time()
            for cid, rec in parts:
                i, n = filled[cid], len(rec)
                times[cid][i : i + n] = rec["log_time"]
                reader._streams[cid].layout.extract(rec, out=out[cid][i : i + n])
                filled[cid] += n
            t5 = time.process_time()
            for key, dt in zip(spent, (t1 - t0, t2 - t1, t3 - t2, t4 - t3, t5 - t4)):
                spent[key] += dt
        return spent
    finally:
        reader.close()


def memory_bandwidth(nbytes: int) -> float:
    """Bytes/s of one large copy (read + write of ``nbytes``) on this machine."""
    src = np.ones(nbytes, dtype=np.uint8)
    dst = np.empty_like(src)
    np.copyto(dst, src)
    best = min(_timed_copy(dst, src) for _ in range(5))
    return nbytes / best


def _timed_copy(dst, src) -> float:
    t0 = time.perf_counter()
    np.copyto(dst, src)
    return time.perf_counter() - t0


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="python -m bench.bench_import", description=__doc__,
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--frames", type=int, default=250_000, help="Tekscan frames in each file (default 250000)")
    p.add_argument("--repeats", type=int, default=5,
                   help="timed imports of each file, taking turns; the best counts (default 5)")
    p.add_argument("--dir", default=None, help="scratch folder (default: a temporary folder)")
    args = p.parse_args(argv)
    pattern = tekscan_pattern(20.0)
    per = sum(len(b) for b in pattern)
    repeats = max(1, -(-args.frames // per))
    if args.dir:
        os.makedirs(args.dir, exist_ok=True)
    with tempfile.TemporaryDirectory(dir=args.dir, prefix="bench-import-") as folder:
        paths = {fmt: os.path.join(folder, f"tekscan.{fmt}") for fmt in ("mcap", "xml")}
        for fmt, path in paths.items():
            frames = write_tekscan(path, pattern, repeats)
        t_ns, values = load_ours(paths["mcap"])
        paths["xdf"] = os.path.join(folder, "tekscan.xdf")
        write_xdf(paths["xdf"], t_ns, values, rate_hz=500.0)
        runs = {
            "mcap (handle importer)": ("mcap", lambda: load_ours(paths["mcap"])),
            "xml (handle importer)": ("xml", lambda: load_ours(paths["xml"])),
            "xdf (pyxdf, defaults)": ("xdf", lambda: load_pyxdf(paths["xdf"], fast=False)),
            "xdf (pyxdf, no clock sync/dejitter)": ("xdf", lambda: load_pyxdf(paths["xdf"], fast=True)),
        }
        for name, (fmt, fn) in runs.items():
            check(fmt, fn(), t_ns, values)  # also warms the page cache
        load_before = os.getloadavg()[0]
        secs, cpu = best_interleaved({name: fn for name, (_, fn) in runs.items()}, args.repeats)
        load_after = os.getloadavg()[0]
        split = {name: where_time_goes(fn) for name, (_, fn) in runs.items()}
        sizes = {name: os.path.getsize(paths[fmt]) for name, (fmt, _) in runs.items()}
        passes = crc_passes(paths["mcap"], args.repeats)
        phases = min((mcap_phases(paths["mcap"]) for _ in range(3)), key=lambda d: sum(d.values()))
    out_bytes = frames * (TEKSCAN_ELEMENTS + 16)  # values + t_ns and seq (int64 each)
    bw = memory_bandwidth(min(out_bytes, 512 << 20))
    ref_default = secs["xdf (pyxdf, defaults)"]
    ref = min(ref_default, secs["xdf (pyxdf, no clock sync/dejitter)"])  # the faster pyxdf call is the bar
    print(f"{frames:,} Tekscan frames ({TEKSCAN_ELEMENTS} bytes each), one run; best of {args.repeats}; "
          f"memory bandwidth (one large copy) {bw / 1e9:.1f} GB/s; {os.cpu_count()} CPUs, "
          f"load average {load_before:.1f} -> {load_after:.1f} during the timed imports")
    print(f"{'import':38} {'file MB':>8} {'s':>7} {'CPU s':>6} {'frames/s':>12} {'x pyxdf':>8} {'x pyxdf dflt':>12} "
          f"{'out GB/s':>9} {'% of copy bw':>12}  target")
    for name, dt in secs.items():
        fmt = runs[name][0]
        rate = out_bytes / dt
        target = f">= {TARGET_X[fmt]:g}x: {'ok' if ref / dt >= TARGET_X[fmt] else 'BELOW'}" if fmt in TARGET_X else ""
        print(f"{name:38} {sizes[name] / 1e6:8.1f} {dt:7.3f} {cpu[name]:6.3f} {frames / dt:12,.0f} {ref / dt:8.2f} "
              f"{ref_default / dt:12.2f} {rate / 1e9:9.2f} {100 * rate / bw:11.1f}%  {target}")
    print("CPU s: the best CPU time of the process (every thread) for one import; the readers use "
          "several threads, pyxdf one")
    print("one CRC-32 pass over the MCAP file (a strict MCAP read makes two: chunk contents and data section): "
          + ", ".join(f"{k} {v * 1e3:.0f} ms" for k, v in passes.items()))
    print("MCAP load work, one thread, CPU ms (the reader shares it among its worker threads): "
          + ", ".join(f"{k} {v * 1e3:.0f}" for k, v in phases.items()) + f"; total {sum(phases.values()) * 1e3:.0f}")
    print("where the time goes (cProfile self time of the importing thread, one import each; profiling adds "
          "overhead; the readers' worker threads show as waiting):")
    for name, (parts, top) in split.items():
        total = sum(parts.values()) or 1.0
        print(f"  {name}: " + ", ".join(f"{k} {v:.3f} s ({100 * v / total:.0f} %)" for k, v in parts.items() if v))
        print("    top: " + "; ".join(f"{f} {v:.3f} s" for f, v in top))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
