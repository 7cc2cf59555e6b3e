"""The live exploration loop: presses found online as the softness model finds them, and
simulated presses in over a real Zenoh router on loopback, a next target out within 100 ms."""

from __future__ import annotations

import json
import threading
import time

import numpy as np
import pytest

from acq_common.messages import Keys
from acq_common.zenoh_config import ZenohSettings
from acq_models.exploration.live import POSE, TACTILE, LiveExplorer, PressDetector, main
from acq_models.haptic_grid import HapticGrid
from acq_models.softness import (
    ContactSeries,
    SoftnessModel,
    detect_presses,
    fit_press,
)
from formats.regions import FingertipPad
from tests.support.zenoh_router import router_endpoint, wait_until, zclient, zrouter  # noqa: F401

PAD = FingertipPad.load()
PERIOD_NS = 20_000_000  # 50 Hz


def press_samples(x: float, y: float, t0_ns: int, *, stiffness: float = 400.0):
    """Tactile frames (361,) and poses (8, 7) of one press-and-release at (x, y): 12 samples in, 8 out, then rest."""
    depth = np.r_[np.linspace(0.0, 0.6, 12), np.linspace(0.55, 0.0, 8), 0.0, 0.0]
    frames, poses = [], []
    for k, d in enumerate(depth):
        c_p = stiffness * d**1.5 + (6.0 if d > 0 else 0.0)
        active = int(np.clip(np.ceil(16 * d / 0.6), 1, 16)) if d > 0 else 0
        frame = np.zeros(361)
        if active:
            frame[PAD.elements.ravel()[:active]] = c_p / active
        pose = np.zeros((8, 7))
        pose[0, :3] = (x, y, 10.0 + d)
        pose[0, 3] = 1.0
        frames.append((t0_ns + k * PERIOD_NS, frame))
        poses.append((t0_ns + k * PERIOD_NS, pose))
    return frames, poses


def model_for_soft() -> SoftnessModel:
    """Two materials; 'soft' centred on what the simulated press fits to."""
    frames, poses = press_samples(5.5, 5.5, 0)
    t = np.array([f[0] for f in frames])
    vals = PAD.take(np.array([f[1] for f in frames]))
    c_p, c_a = vals.sum(axis=1), (vals > 0).sum(axis=1) * PAD.element_area_cm2
    xyz = np.array([p[1][0, :3] for p in poses])
    seg = detect_presses(c_p)[0]
    fit = fit_press(ContactSeries(t, c_p, c_a, xyz), seg)
    cov = lambda v: np.diag((0.2 * np.abs(v) + 1.0) ** 2)  # noqa: E731
    return SoftnessModel(("hard", "soft"), mu_N=[fit.N * 4, fit.N], sigma_N=[cov(fit.N * 4), cov(fit.N)],
                         mu_A=[fit.A * 4, fit.A], sigma_A=[cov(fit.A * 4), cov(fit.A)])


def explorer(model) -> LiveExplorer:
    grid = HapticGrid.create(model.materials, (0.0, 19.5), (0.0, 19.5), 1.0)
    return LiveExplorer(model, "soft", grid, pad=PAD, detector=PressDetector(4.0, 40.0, 4))


def test_online_detector_finds_the_presses_the_batch_detector_finds():
    rng = np.random.default_rng(4)
    c_p = np.concatenate([np.r_[np.linspace(0, h, n), np.linspace(h, 0, 5), np.zeros(3)] for h, n in ((80, 8), (30, 6), (90, 3), (60, 10))])
    c_p = np.clip(c_p + rng.normal(0, 0.5, len(c_p)), 0, None)
    det = PressDetector(4.0, 40.0, 4)
    online = [seg for k, v in enumerate(c_p) if (seg := det.add(k, float(v), 1.0)) is not None]
    batch = detect_presses(c_p)
    assert [(s[0][0], len(s)) for s in online] == [(b.start, b.end - b.start) for b in batch]
    assert len(batch) == 2 and det.short == 1  # 30 never reaches 'on'; the 3-sample rise is too short


def test_live_explorer_in_process():
    ex = explorer(model_for_soft())
    frames, poses = press_samples(7.5, 3.5, 10**18)
    out = None
    for (t, f), (tp, p) in zip(frames, poses):
        ex.add_pose(tp, p)
        out = ex.add_tactile(t, f) or out
    assert out is not None and ex.presses == 1
    assert out.target["press_cell"] == [3, 7] and out.target["material"] == "soft"
    assert out.target["next_cell"] != [3, 7]
    assert np.sum(out.attention["attention"]) == pytest.approx(1.0)
    assert np.array(out.grid["presses"]).sum() == 1


def test_a_press_waits_for_the_tracker_poses_up_to_its_peak():
    """Tactile samples ahead of the tracker's (another client, lagging): the press is handled when the poses
    reach its peak, and fitted on real positions, not on the last pose held."""
    ex = explorer(model_for_soft())
    frames, poses = press_samples(7.5, 3.5, 10**18)
    ex.add_pose(*poses[0])
    assert all(ex.add_tactile(t, f) is None for t, f in frames)  # complete, but no pose beyond the onset yet
    assert ex.presses == 0 and not ex.skipped
    results = [ex.add_pose(t, p) for t, p in poses[1:]]
    done = [k for k, r in enumerate(results, start=1) if r is not None]
    assert done == [11]  # the pose at the peak (sample 11 of the rise) releases it
    out = results[11 - 1]
    assert out.target["press_cell"] == [3, 7] and out.target["material"] == "soft"
    assert ex.presses == 1 and not ex.skipped


def test_a_press_whose_poses_never_come_is_fitted_after_the_wait_and_reported():
    ex = explorer(model_for_soft())
    frames, poses = press_samples(7.5, 3.5, 10**18)
    ex.add_pose(*poses[0])
    release = next(t for k, (t, f) in enumerate(frames) if k and f.sum() == 0)
    for t, f in frames:
        ex.add_tactile(t, f)
    rest = np.zeros(361)
    assert ex.add_tactile(release + ex.pose_wait_ns, rest) is None and not ex.skipped  # still waiting
    assert ex.add_tactile(release + ex.pose_wait_ns + PERIOD_NS, rest) is None  # waited: fitted on the held pose
    assert ex.presses == 0 and len(ex.skipped) == 1 and "same regressor value" in ex.skipped[0]


def test_press_with_no_tracker_position_is_reported():
    ex = explorer(model_for_soft())
    frames, _ = press_samples(7.5, 3.5, 0)
    assert all(ex.add_tactile(t, f) is None for t, f in frames)
    assert ex.presses == 0 and "no tracker position" in ex.skipped[0]


def test_live_loop_over_zenoh_publishes_a_target_within_100_ms(router_endpoint, zrouter, zclient):  # noqa: F811
    import zenoh

    keys = Keys()
    ex = explorer(model_for_soft())
    got: list[tuple[float, dict]] = []
    sub = zclient.declare_subscriber(keys.explore("target"), lambda s: got.append((time.monotonic(), json.loads(s.payload.to_bytes()))))
    tac = zclient.declare_publisher(keys.live("sim-tekscan", TACTILE), congestion_control=zenoh.CongestionControl.BLOCK)
    pos = zclient.declare_publisher(keys.live("sim-liberty", POSE), congestion_control=zenoh.CongestionControl.BLOCK)
    stop, ready = threading.Event(), threading.Event()
    conf = ZenohSettings(connect=[router_endpoint]).client_config(wait=False)
    thread = threading.Thread(target=main, args=(conf, keys, ex), kwargs={"max_presses": 3, "stop": stop, "ready": ready}, daemon=True)
    thread.start()
    try:
        assert ready.wait(10), "the explorer did not start"
        rest = json.dumps({"t_ns": 1, "seq": 0, "values": np.zeros((8, 7)).tolist()})
        wait_until(lambda: pos.put(rest) or ex.received[POSE] > 0, 10, "the explorer to receive live poses")
        latencies = []
        for n, (x, y) in enumerate([(4.5, 4.5), (12.5, 6.5), (9.5, 15.5)], start=1):
            frames, poses = press_samples(x, y, 10**18 + n * 10**9)
            touched = False
            for (t, f), (tp, p) in zip(frames, poses):
                pos.put(json.dumps({"t_ns": tp, "seq": 0, "values": p.tolist()}))
                tac.put(json.dumps({"t_ns": t, "seq": 0, "values": f.tolist()}))
                touched |= f.sum() > 0
                if touched and f.sum() == 0:  # the release: the sample that completes the press
                    sent = time.monotonic()
                    wait_until(lambda: len(got) >= n, 5, f"the target after press {n}", poll=0.001)
                    latencies.append(got[-1][0] - sent)
                    break
            msg = got[-1][1]
            assert msg["press"] == n and msg["press_cell"] == [int(y), int(x)] and msg["material"] == "soft"
            assert msg["next_cell"] != msg["press_cell"]
        print("press -> target latencies (ms):", [round(v * 1e3, 1) for v in latencies])
        assert max(latencies) < 0.100
        thread.join(10)
        assert not thread.is_alive()
    finally:
        stop.set()
        thread.join(10)
        sub.undeclare()
        tac.undeclare()
        pos.undeclare()


def test_cli_live_refuses_a_material_the_model_does_not_know(tmp_path, capsys):
    from acq_console.main import main as handle

    path = tmp_path / "softness.json"
    model_for_soft().save(path)
    assert handle(["explore", "live", "--model", str(path), "--material", "velvet", "--extent", "0", "10", "0", "10"]) == 1
    assert "task material 'velvet' is not one of the softness model's (hard, soft)" in capsys.readouterr().err
