"""Run coverage: gaps on the seq grid, the verdict's reasons and tolerances, and the models'
refusal of recordings that do not hold their whole run."""

from __future__ import annotations

import numpy as np

import importers
from acq_console.main import main
from acq_synthetic.scenarios import GraspScenario, record_grasp
from formats import open_writer
from formats.coverage import COMPLETE, INCOMPLETE, GapTracker, judge_client, judge_stream
from formats.frames import FrameBlock

P = 10_000_000  # 100 Hz
T0 = 1_700_000_000_000_000_000


def _grid(n, start=0):
    seq = np.arange(start, start + n, dtype=np.int64)
    return T0 + seq * P, seq


def test_an_unbroken_stream_has_no_gaps_even_split_into_blocks():
    t, s = _grid(1000)
    g = GapTracker(P)
    for k in range(0, 1000, 7):
        g.add(t[k:k + 7], s[k:k + 7])
    assert g.n_gaps == 0 and g.lost_ns == 0


def test_missing_samples_are_judged_on_the_seq_grid():
    t, s = _grid(100)
    keep = np.r_[0:40, 45:100]  # 5 missing
    t = t[keep] + 3_000_000 * (np.arange(len(keep)) % 2)  # read-time jitter does not matter
    g = GapTracker(P)
    g.add(t, s[keep])
    assert (g.n_gaps, g.missing, g.lost_ns) == (1, 5, 5 * P)
    assert g.gaps[0].reason == "missing samples" and g.gaps[0].missing == 5


def test_a_backwards_seq_is_a_reset_and_a_long_silence_is_a_time_gap():
    t1, s1 = _grid(50)
    t2, s2 = _grid(50)
    t2 = t2 + 50 * P + 2_000_000_000  # a reconnect 2 s later, counting from 0 again
    g = GapTracker(P)
    g.add(np.r_[t1, t2], np.r_[s1, s2])
    assert g.seq_resets == 1 and g.lost_ns == 2_000_000_000
    t3, s3 = _grid(10, start=100)
    t3 = t3 + 5_000_000_000  # seq goes on, but 5 s passed: the device paused
    g2 = GapTracker(P)
    g2.add(np.r_[t1, t3], np.r_[np.arange(50), np.arange(50, 60)])
    assert g2.time_gaps == 1 and g2.seq_resets == 0


def test_verdict_complete_within_tolerance_and_each_reason_named():
    start, stop = T0, T0 + 10_000_000_000
    ok = judge_stream(start_ns=start, stop_ns=stop, rate_hz=100, count=1000, first_ns=start + P, last_ns=stop - P)
    assert ok["verdict"] == COMPLETE and ok["reasons"] == []
    late = judge_stream(start_ns=start, stop_ns=stop, rate_hz=100, count=360, first_ns=start + 6_400_000_000,
                        last_ns=stop - P)
    assert late["verdict"] == INCOMPLETE
    assert any("late first sample: 6.400 s" in r for r in late["reasons"])
    assert any("rate x duration" in r for r in late["reasons"])
    early = judge_stream(start_ns=start, stop_ns=stop, rate_hz=100, count=530, first_ns=start,
                         last_ns=stop - 4_700_000_000)
    assert any("early last sample: 4.700 s" in r for r in early["reasons"])
    # 2 % of 1000 plus two samples may be missing without a gap being seen (a slow device clock)
    assert judge_stream(start_ns=start, stop_ns=stop, rate_hz=100, count=978, first_ns=start,
                        last_ns=stop - P)["verdict"] == COMPLETE
    assert judge_stream(start_ns=start, stop_ns=stop, rate_hz=100, count=977, first_ns=start,
                        last_ns=stop - P)["verdict"] == INCOMPLETE


def test_client_verdict_counts_drops_outages_and_the_close():
    start, stop = T0, T0 + 10_000_000_000
    good = {"count": 1000, "first_t_ns": start, "last_t_ns": stop - P, "rate_hz": 100}
    assert judge_client(start_ns=start, stop_ns=stop, offset_ns=0, streams={"x/y": good},
                        closed="clean")["verdict"] == COMPLETE
    out = judge_client(start_ns=start, stop_ns=stop, offset_ns=0, streams={"x/y": good}, dropped=766,
                       closed="disk_full", reason="write failed (disk full)",
                       outages=[{"kind": "device_lost", "t_ns": start + 1, "end_ns": start + 7_200_000_001,
                                 "lost_ns": 7_200_000_000, "text": "port went away"}])
    text = " ".join(out["reasons"])
    assert out["verdict"] == INCOMPLETE
    assert "766 sample(s) dropped" in text and "closed disk_full" in text and "7.200 s lost" in text
    # the client clock is shifted by offset_ns from the coordinator's
    shifted = {**good, "first_t_ns": start - 300_000_000, "last_t_ns": stop - P - 300_000_000}
    assert judge_client(start_ns=start, stop_ns=stop, offset_ns=300_000_000, streams={"x/y": shifted},
                        closed="clean")["verdict"] == COMPLETE


def _with_a_hole(src, dst):
    """A copy of ``src`` with 100 samples of its tactile stream taken out."""
    rec = importers.load(src)
    with open_writer(str(dst), rec.header) as w:
        for name, s in rec.streams.items():
            keep = np.r_[0:500, 600:len(s)] if len(s) > 700 else np.arange(len(s))
            w.write_block(FrameBlock(name, s.t_ns[keep], s.seq[keep], s.values[keep]))
        for c in rec.clock:
            w.add_clock(c)


def test_models_refuse_an_incomplete_recording_unless_allowed(tmp_path, capsys):
    full = tmp_path / "full.mcap"
    record_grasp(full, GraspScenario.demonstration("Primitive_3", 4.0, seed=1))
    holed = tmp_path / "holed.mcap"
    _with_a_hole(full, holed)
    assert importers.issues(importers.load(full)) == []
    assert any("100 samples missing" in i for i in importers.issues(importers.load(holed)))
    assert main(["grasp", "windows", str(full), "--out", str(tmp_path / "a.csv")]) == 0
    capsys.readouterr()
    assert main(["grasp", "windows", str(holed), "--out", str(tmp_path / "b.csv")]) == 1
    err = capsys.readouterr().err
    assert "incomplete" in err and "100 samples missing" in err and "--allow-incomplete" in err
    assert main(["grasp", "windows", str(holed), "--allow-incomplete", "--out", str(tmp_path / "b.csv")]) == 0
    assert "incomplete" in capsys.readouterr().err  # used, and said so


def test_parse_errors_and_rejected_frames_make_a_run_incomplete_and_say_how_many_and_why():
    start, stop = T0, T0 + 10_000_000_000
    good = {"count": 1000, "first_t_ns": start, "last_t_ns": stop - P, "rate_hz": 100}
    out = judge_client(start_ns=start, stop_ns=stop, offset_ns=0, streams={"x/y": good}, closed="clean",
                       parse_errors=278, rejected={"too_early": 3, "value_range": 1})
    assert out["verdict"] == INCOMPLETE
    assert "278 parse error(s)" in out["reasons"][0]
    assert "4 frame(s) rejected as none the device sends (too_early 3, value_range 1)" == out["reasons"][1]
    only = judge_client(start_ns=start, stop_ns=stop, offset_ns=0, streams={"x/y": good}, closed="clean",
                        rejected={"counter": 1})
    assert only["verdict"] == INCOMPLETE and "(counter 1)" in only["reasons"][0]


def test_a_device_counter_that_runs_on_means_nothing_is_missing_whatever_the_stamps():
    # Read-time stamps of a loaded host may bunch up and leave a hole; when seq is the device's own
    # counter an unbroken one says every sample is there. A driver's count of what arrived does not.
    t, s = _grid(100)
    t = t.copy()
    t[50:] += 400_000_000  # 0.4 s hole in the stamps, seq unbroken
    device, driver = GapTracker(P, judge_time=False), GapTracker(P)
    device.add(t, s)
    driver.add(t, s)
    assert device.n_gaps == 0
    assert driver.time_gaps == 1 and driver.gaps[0].reason == "time gap"
