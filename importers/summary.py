"""Summarise a recording without keeping its samples: what ``handle inspect`` prints.

Per stream: samples, first/last ``t_ns``, span, effective rate, sequence gaps
(samples the device or driver numbered but that are not in the file), time
steps that go backwards. Per file: header, clock records, footer (or that the
file was cut before it) and what a non-strict read had to skip.
"""

from __future__ import annotations

import os
from dataclasses import dataclass
from typing import Any

import numpy as np

import formats
from formats.catalog import stream

from .convert import progress_bar, tracked_blocks
from .coverage import OUTAGE_KINDS, footer_issues, gap_issues, tracker_of


@dataclass
class StreamSummary:
    """Running statistics of one stream, updated a block at a time."""

    name: str
    samples: int = 0
    first_t_ns: int | None = None
    last_t_ns: int | None = None
    last_seq: int | None = None
    seq_gaps: int = 0
    missing: int = 0
    backwards: int = 0

    header: Any = None  # the file's header: its rate and who numbers the samples

    def __post_init__(self) -> None:
        self.tracker = tracker_of(self.name, self.header)

    def add(self, t_ns: np.ndarray, seq: np.ndarray) -> None:
        n = len(t_ns)
        if n == 0:
            return
        self.tracker.add(t_ns, seq)
        if self.last_t_ns is None:
            self.first_t_ns = int(t_ns[0])
        else:  # compare across the block boundary too
            t_ns = np.concatenate([[self.last_t_ns], t_ns])
            seq = np.concatenate([[self.last_seq], seq])
        dseq = np.diff(seq)
        gaps = dseq > 1
        self.seq_gaps += int(gaps.sum())
        self.missing += int((dseq[gaps] - 1).sum())
        self.backwards += int((np.diff(t_ns) < 0).sum())
        self.samples += n
        self.last_t_ns, self.last_seq = int(t_ns[-1]), int(seq[-1])

    def to_dict(self) -> dict[str, Any]:
        first, last = self.first_t_ns, self.last_t_ns
        span = (last - first) / 1e9 if self.samples > 1 and first is not None and last is not None else 0.0
        spec = stream(self.name)
        return {
            "samples": self.samples,
            "first_t_ns": self.first_t_ns,
            "last_t_ns": self.last_t_ns,
            "duration_s": span,
            "rate_hz": (self.samples - 1) / span if span > 0 else None,
            "nominal_rate_hz": spec.rate_hz,
            "seq_gaps": self.seq_gaps,
            "missing_samples": self.missing,
            "time_steps_backwards": self.backwards,
            "seq_resets": self.tracker.seq_resets,
            "time_gaps": self.tracker.time_gaps,
            "lost_s": self.tracker.lost_ns / 1e9,
            "gap_list": [g.to_dict() for g in self.tracker.gaps],
            "dtype": spec.dtype.name,
            "shape": list(spec.shape),
        }


def inspect_file(path: str | os.PathLike, *, strict: bool = True, progress: bool | None = None) -> dict[str, Any]:
    """Read ``path`` once, streaming, and return a JSON-able summary."""
    path = os.fspath(path)
    fmt = formats.detect_format(path)
    if fmt.startswith("frames-"):
        from formats.camera.inspect import inspect_frames

        return inspect_frames(path, strict=strict)
    with formats.open_reader(path, strict=strict) as reader:
        header = reader.header
        stats = {n: StreamSummary(n, header=header) for n in header.streams}
        with progress_bar(reader, progress) as bar:
            for block in tracked_blocks(reader, bar):
                stats.setdefault(block.stream, StreamSummary(block.stream, header=header)).add(block.t_ns, block.seq)
        footer, clock, problems = reader.footer, list(reader.clock), list(reader.problems)
        events = list(getattr(reader, "events", []))
    found = [i for n, s in stats.items() for i in gap_issues(n, s.tracker, s.samples)] + footer_issues(footer)
    found += [f"{e.kind} at {e.t_ns}: {e.text}" for e in events if e.kind in OUTAGE_KINDS]
    return {
        "file": path,
        "format": fmt,
        "size_bytes": os.path.getsize(path),
        "device": header.device,
        "header": header.to_dict(),
        "streams": {n: s.to_dict() for n, s in stats.items()},
        "clock": [c.to_dict() for c in clock],
        "events": [e.to_dict() for e in events],
        "footer": footer.to_dict() if footer else None,
        "closed": footer.closed if footer else "cut (no footer)",
        "problems": problems,
        "issues": found,
    }


def _ns(t: int | None) -> str:
    if t is None:
        return "-"
    import datetime as dt

    stamp = dt.datetime.fromtimestamp(t / 1e9, dt.timezone.utc)
    return stamp.strftime("%Y-%m-%d %H:%M:%S.%f")[:-3] + " UTC"


def _rejected(rejected: dict[str, int]) -> str:
    return f"{sum(rejected.values())} (" + ", ".join(f"{k} {n}" for k, n in sorted(rejected.items())) + ")"


def format_report(r: dict[str, Any]) -> str:
    """The human-readable text of a summary from :func:`inspect_file`."""
    if r.get("kind") == "frames":
        from formats.camera.inspect import format_frames_report

        return format_frames_report(r)
    h = r["header"]
    lines = [
        f"{r['file']}: {r['format']} recording, {r['size_bytes']:,} bytes",
        f"  device     {r['device']}  ({', '.join(f'{k}={_short(v)}' for k, v in h.get('device_info', {}).items()) or 'no device info'})",
        f"  ids        client={h.get('client_id')} session={h.get('session_id') or '-'} run={h.get('run_id') or '-'}"
        f" host={h.get('host')}",
        "  streams",
    ]
    for name, s in r["streams"].items():
        rate = f"{s['rate_hz']:.2f} Hz" if s["rate_hz"] else "-"
        lines.append(f"    {name:<22} {s['samples']:>10,} samples  {s['duration_s']:10.3f} s  {rate:>12}"
                     f" (nominal {s['nominal_rate_hz']:g})  gaps {s['seq_gaps']} ({s['missing_samples']} missing)"
                     + (f"  {s['time_steps_backwards']} backwards steps" if s["time_steps_backwards"] else "")
                     + (f"  {s['seq_resets']} seq resets" if s["seq_resets"] else "")
                     + (f"  {s['lost_s']:.3f} s lost" if s["lost_s"] else ""))
        for g in s["gap_list"][:20]:
            lines.append(f"    {'':<22} gap {_ns(g['start_ns'])} .. {_ns(g['end_ns'])}  {g['reason']}"
                         + (f" ({g['missing']} missing)" if g["missing"] else ""))
        lines.append(f"    {'':<22} {_ns(s['first_t_ns'])} .. {_ns(s['last_t_ns'])}")
    lines.append(f"  clock      {len(r['clock'])} record(s)")
    for c in r["clock"]:
        extra = "" if c.get("offset_ns") is None else f" offset {c['offset_ns'] / 1e6:+.3f} ms"
        extra += "" if c.get("error_ns") is None else f" ± {c['error_ns'] / 1e6:.3f} ms"
        lines.append(f"    {c['kind']:<7} {c['phase']:<8} {_ns(c['t_ns'])}{extra}")
    events = r.get("events") or []
    lines.append(f"  events     {len(events)}" + ("" if events else " (no notes, markers or outages)"))
    for e in events:
        end = f" .. {_ns(e['end_ns'])}" if e.get("end_ns") is not None else ""
        lines.append(f"    {e['kind']:<18} {_ns(e['t_ns'])}{end}  {e.get('stream') or ''}{' ' if e.get('stream') else ''}"
                     f"{e.get('text') or ''}")
    f = r["footer"]
    if f is None:
        lines.append("  closed     NO FOOTER: the file was cut short (crash or still being written)")
    else:
        lines.append(f"  closed     {f['closed']}" + (f" ({f['reason']})" if f.get("reason") else "")
                     + f" at {_ns(f.get('closed_ns'))}; driver dropped {f['dropped']}, parse errors {f['parse_errors']}"
                     + (f", rejected {_rejected(f['rejected'])}" if f.get("rejected") else ""))
    lines.append(f"  coverage   {'no problem found' if not r['issues'] else 'INCOMPLETE: ' + '; '.join(r['issues'])}")
    if r["problems"]:
        lines.append(f"  problems   {len(r['problems'])} damaged part(s) skipped:")
        lines.extend(f"    {p}" for p in r["problems"])
    else:
        lines.append("  problems   none")
    return "\n".join(lines)


INFO_TEXT_MAX = 60  # a device-info value longer than this (an LSL stream's XML description) is shown by its size


def _short(value) -> str:
    text = str(value)
    if len(text) <= INFO_TEXT_MAX and "\n" not in text:
        return text
    return f"<{len(text)} characters>"
