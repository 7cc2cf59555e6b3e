"""A replayed camera recording checked against its original (``handle replay --check``).

Every stream, frame by frame (:func:`compare_frame_stream`): the same number of frames
with the same sequence numbers (a frame the original dropped stays missing), the same
pictures (a JPEG's bytes equal; a depth frame's pixels equal once decoded: the client
encodes the replayed Z16 again), and the frames' ``t_ns`` by the timing rule of every
replayed stream (:func:`replay.checks.timing_check`). A recording of several streams is
checked for how its frames pair too (:func:`compare_pairing`): each pair of the original
(formats/camera/pairing.py, the first stream with each other one) is found in the replay by
its frames' numbers, and the time between its two frames must be the original's (divided by
the speed) within the timing tolerance, as an absolute difference: the offset between
the streams is what pairing measures, so no constant shift is taken off. Both pairing
reports, the original's and the replay's, are printed.
"""

from __future__ import annotations

import numpy as np

from formats.camera.pairing import pair, pairing_report
from importers.frames import CameraRecording, FrameSeries

from .checks import TIMING_TOLERANCE_MS, StreamCheck, count_problems, missing_stream, timing_check


def compare_frames(run: int, cid: str, a: CameraRecording, b: CameraRecording | None, speed: float) -> list[StreamCheck]:
    """Check a replayed camera recording ``b`` against its original ``a``: each stream, then each pair."""
    names = list(a.header.streams)
    checks = [compare_frame_stream(run, cid, n, a.streams[n], b.streams.get(n) if b is not None else None, speed,
                                   depth=a.header.encoding(n) == "png") for n in names]
    if b is not None and list(b.header.streams) != names:
        checks[0].problems.append(f"{cid}: the replay records streams {', '.join(b.header.streams)}, "
                                  f"the original {', '.join(names)}")
    if b is not None:
        checks += [compare_pairing(run, cid, a, b, names[0], other, speed) for other in names[1:]
                   if other in b.streams and names[0] in b.streams]
    return checks


def compare_frame_stream(run: int, cid: str, name: str, orig: FrameSeries, new: FrameSeries | None, speed: float, *,
                         depth: bool) -> StreamCheck:
    """One stream's frames: count, sequence numbers, pictures (``depth``: by decoded pixels, else the
    bytes), relative timing."""
    if new is None:
        return missing_stream(run, cid, name, len(orig))
    problems = count_problems(cid, name, len(orig), len(new), "frames")
    n = min(len(orig), len(new))
    same = (lambda i: np.array_equal(orig.picture(i), new.picture(i))) if depth else (
        lambda i: orig.encoded(i).data == new.encoded(i).data)
    differ = [i for i in range(n) if orig.seq[i] != new.seq[i] or not same(i)]
    if differ:
        what = "pixels" if depth else "bytes"
        problems.append(f"{cid} {name}: frames differ ({what} or seq) in {len(differ)} frames (first at frame {differ[0]})")
    tmax, tp99, late = timing_check(cid, name, orig.t_ns[:n], new.t_ns[:n], speed)
    return StreamCheck(run, cid, name, len(orig), len(new), n > 0 and not differ, tmax, tp99, problems + late)


def compare_pairing(run: int, cid: str, a: CameraRecording, b: CameraRecording, first: str, other: str,
                    speed: float) -> StreamCheck:
    """How ``first``'s and ``other``'s frames pair in the replay against the original: ``original`` counts
    the original's pairs, ``replayed`` those found in the replay (both frames, by number); the timing
    columns are each pair's ``|replayed - original / speed|`` time between its frames."""
    label = f"{first} ~ {other}"
    period = _period_ns(a, first)
    oa, ob, na, nb = a.streams[first], a.streams[other], b.streams[first], b.streams[other]
    ia, ib, diff = pair(oa.t_ns, ob.t_ns, period)
    reports = (pairing_report(first, oa.t_ns, other, ob.t_ns, period),
               pairing_report(first, na.t_ns, other, nb.t_ns, max(1, round(period / speed))))
    at_a, at_b = _index_of_seq(na), _index_of_seq(nb)
    found = [(k, at_a[oa.seq[i]], at_b[ob.seq[j]]) for k, (i, j) in enumerate(zip(ia, ib))
             if oa.seq[i] in at_a and ob.seq[j] in at_b]
    problems = []
    if len(found) != len(ia):
        problems.append(f"{cid} {label}: {len(ia) - len(found)} of the original's {len(ia)} frame pairs "
                        f"not in the replay")
    tmax = tp99 = None
    if found:
        new_diff = np.array([nb.t_ns[y] - na.t_ns[x] for _, x, y in found], np.float64)
        err = np.abs(new_diff - diff[[k for k, _, _ in found]] / speed) / 1e6
        tmax, tp99 = float(err.max()), float(np.percentile(err, 99))
        if tp99 > TIMING_TOLERANCE_MS:
            problems.append(f"{cid} {label}: the time between paired frames differs from the original's by "
                            f"{tp99:.2f} ms for 1 % of pairs (max {tmax:.2f} ms; limit {TIMING_TOLERANCE_MS:g} ms)")
    return StreamCheck(run, cid, label, len(ia), len(found), len(found) == len(ia) > 0, tmax, tp99, problems,
                       pairing=reports)


def _period_ns(recording: CameraRecording, name: str) -> int:
    """A stream's frame period: from its recorded frame rate, else its median frame spacing."""
    fps = float(recording.header.sensors.get(name, {}).get("fps") or 0)
    if fps > 0:
        return int(1e9 / fps)
    t = recording.streams[name].t_ns
    return int(np.median(np.diff(t))) if len(t) > 1 else 1


def _index_of_seq(series: FrameSeries) -> dict[int, int]:
    return {int(q): i for i, q in enumerate(series.seq)}
