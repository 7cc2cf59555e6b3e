"""The models in the demo: scenario worlds as simulator sources, and the models run on
sessions — files written from the worlds (fast) and sessions recorded by the real
coordinator, simulators and clients of replay.lab (slow)."""

import io
import json
import os
import re

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from acq_models.demo import counter_times, run_on_session
from acq_models.grasp import discretise
from acq_synthetic.scenarios import PRIMITIVE_PATTERNS, Shifted, write_recording
from acq_synthetic.worlds import RECOMMENDED_RUN_S, GraspWorld, SoftnessWorld, WorldClock, make_world, scenario_sources
from formats.catalog import stream
from formats.regions import PRIMITIVES, RegionTable

PNG = b"\x89PNG\r\n\x1a\n"
WORLD_T0 = 1_800_000_000.0  # a wall-clock instant (s) for sessions written from files


def summary(session_dir):
    return json.loads(open(os.path.join(session_dir, "models", "summary.json")).read())


def assert_pngs(paths, names):
    assert sorted(os.path.basename(p) for p in paths) == sorted(names)
    for p in paths:
        assert open(p, "rb").read(8) == PNG


# --- the worlds ------------------------------------------------------------------------
def test_world_clock_settles_on_the_least_late_block_and_restarts_with_the_device():
    now = [1000.05]
    clock = WorldClock(skip_s=1.0, now=lambda: now[0])
    np.testing.assert_allclose(clock.world(np.array([0.0, 0.002])), [1000.05, 1000.052])  # first block 50 ms late
    now[0] = 1000.064  # the next block on time: the offset settles 50 ms earlier
    np.testing.assert_allclose(clock.world(np.array([0.064])), [1000.064])
    now[0] = 1000.9  # a block 0.8 s late on a busy host: still the same world time
    np.testing.assert_allclose(clock.world(np.array([0.128])), [1000.128])
    now[0] = 1010.0  # streaming restarted for a new run: device time starts at 0 again
    np.testing.assert_allclose(clock.world(np.array([0.0, 0.5])), [1010.0, 1010.5])
    now[0] = 1013.0  # the simulator skipped ahead after a 2.5-s stall: device time went on by 0.5 s only
    np.testing.assert_allclose(clock.world(np.array([0.5])), [1013.0])
    assert len(clock.world(np.array([]))) == 0


def test_grasp_world_repeats_one_order_with_new_variations():
    world = GraspWorld(seed=3)
    assert sorted(world.order) == sorted(PRIMITIVES)
    mids = WORLD_T0 + np.arange(40) + 0.5
    labels = world.labels_at(mids)
    for k in range(len(labels) - 6):  # any 7 consecutive seconds hold every primitive
        assert set(labels[k:k + 7]) == set(PRIMITIVES)
    regions = RegionTable.load()
    values = world.block("tekscan/pressure", mids)
    levels = discretise(regions.region_means(values.astype(float)))
    expected = np.array([PRIMITIVE_PATTERNS[lab] for lab in labels])
    agree = np.mean(levels == expected)
    assert 0.8 < agree < 1.0  # the patterns, a region now and then one level off
    a, b = (world.block("tekscan/pressure", np.array([WORLD_T0 + 0.5 + k * world.period_s])) for k in (0, 1))
    assert labels[0] == world.labels_at(np.array([WORLD_T0 + 0.5 + world.period_s]))[0]
    assert not np.array_equal(a, b)  # the same primitive, held differently


def test_glove_and_pad_of_one_grasp_world_agree():
    sources = scenario_sources("grasp", seed=1)
    assert set(sources) == {"tekscan", "cyberglove"}
    now = [WORLD_T0 + 10.0]
    for view in sources.values():
        view.clock = WorldClock(now=lambda: now[0])
    t = np.arange(0, 7, 0.01)
    tactile = sources["tekscan"].block("tekscan/pressure", t).reshape(len(t), -1).mean(axis=1)
    glove = sources["cyberglove"].block("cyberglove/joints", t).reshape(len(t), -1).mean(axis=1)
    assert np.corrcoef(tactile, glove)[0, 1] > 0.9
    labels = np.array(sources["tekscan"].world.labels_at(now[0] + t))
    held = (now[0] + t) % 1.0 > 0.15  # past the cross-fade into the segment
    assert tactile[held & (labels == "Primitive_7")].max() < 10 < 50 < tactile[held & (labels == "Primitive_3")].min()


def test_softness_world_alternates_materials_and_presses_deeper_into_the_soft_side():
    world = SoftnessWorld(seed=2)
    obj = world.obj
    for c in (0, 1, 5):
        presses = world.cycle(c).presses
        assert [obj.material_at(p.x, p.y) for p in presses] == [(c * world.n + j) % 2 for j in range(world.n)]
        for p in presses:
            assert obj.x_cm[0] < p.x < obj.x_cm[1] and obj.y_cm[0] < p.y < obj.y_cm[1]
            assert abs(p.x - obj.split_x) >= 0.3
            assert p.stiffness == pytest.approx(obj.materials[p.material].stiffness, rel=0.2)
        soft = [p.depth_cm for p in presses if p.material == 0]
        hard = [p.depth_cm for p in presses if p.material == 1]
        assert min(soft) > max(hard)


def test_sources_give_catalog_values_at_the_nominal_rates():
    for scenario in ("grasp", "softness"):
        for device, view in scenario_sources(scenario).items():
            for name in {"tekscan": ["tekscan/pressure"], "polhemus": ["polhemus/pose"],
                         "cyberglove": ["cyberglove/joints", "cyberglove/status"]}[device]:
                spec = stream(name)
                t = np.arange(32) / spec.rate_hz
                values = view.block(name, t)
                assert values.dtype == spec.dtype and values.shape == (32, *spec.shape)
                assert np.all(np.isfinite(values))  # every plugged-in tracker station has a pose
    with pytest.raises(ValueError, match="unknown scenario"):
        scenario_sources("juggling")


@settings(max_examples=60, deadline=None)
@given(lags=st.lists(st.integers(0, 400_000_000), min_size=2, max_size=200), gaps=st.data(),
       rate=st.sampled_from([100.0, 240.0, 500.0]))
def test_counter_times_undo_any_host_lag(lags, gaps, rate):
    """Stamps lagging their send times by any amount >= 0 (one sample on time) come back exactly."""
    from formats.recording import StreamData

    lags[gaps.draw(st.integers(0, len(lags) - 1))] = 0
    seq = np.cumsum([0] + gaps.draw(st.lists(st.integers(1, 3), min_size=len(lags) - 1, max_size=len(lags) - 1)))
    sent = 1_800_000_000_000_000_000 + np.rint(seq * 1e9 / rate).astype(np.int64)
    data = StreamData("tekscan/pressure", sent + np.array(lags, dtype=np.int64), seq, np.zeros((len(seq), 361), np.uint8))
    t, lag_ms = counter_times(data, rate)
    np.testing.assert_array_equal(t, sent)
    assert lag_ms == pytest.approx(max(lags) / 1e6)
    data.seq = data.seq[::-1].copy()  # a counter that does not increase: stamps kept
    t, lag_ms = counter_times(data, rate)
    np.testing.assert_array_equal(t, data.t_ns)
    assert np.isnan(lag_ms)


# --- sessions written from the worlds (the lab's layout, files only) ----------------------
def write_session(root, scenario, devices, seconds, runs=2, gap_s=2.3, seed=0, phase_s=0.0):
    """``run-NNN/<device>.mcap`` of a world seen from wall-clock instant WORLD_T0 + phase_s on."""
    world = make_world(scenario, seed=seed)
    for k in range(runs):
        t0 = WORLD_T0 + phase_s + k * (seconds + gap_s)
        for device, name in devices.items():
            os.makedirs(os.path.join(root, f"run-{k + 1:03d}"), exist_ok=True)
            write_recording(os.path.join(root, f"run-{k + 1:03d}", f"{device}.mcap"), Shifted(world, t0), device,
                            {name: stream(name).rate_hz}, seconds, start_ns=int(t0 * 1e9), client_id=device)
    return str(root)


@pytest.mark.parametrize("phase_s", [0.0, 3.37])
def test_grasp_scenario_on_written_runs(tmp_path, phase_s):
    session = write_session(tmp_path, "grasp", {"tekscan": "tekscan/pressure", "cyberglove": "cyberglove/joints"},
                            RECOMMENDED_RUN_S["grasp"], phase_s=phase_s)
    text = io.StringIO()
    plots = run_on_session(session, "grasp", out=text)
    assert_pngs(plots, ["grasp-sequence.png", "grasp-confusion.png", "grasp-glove.png"])
    g = summary(session)["grasp"]
    assert g["missing_from_training"] == [] and g["test_run"] == 2
    assert g["test_windows"] == 32
    assert g["accuracy"] >= 0.7 and g["accuracy_one_primitive"] >= 0.8
    conf = np.array(g["confusion"])
    assert conf.sum() == 32 and np.all(conf.sum(axis=1) > 0)
    assert g["glove"]["correlation"] > 0.9
    said = text.getvalue()
    assert re.search(r"models: grasp, run 2: the hand held pinch \d+ %, tripod \d+ %, .*no contact \d+ % of the time", said)
    assert re.search(r"models: grasp, run 2: the model recognised .* of the time", said)
    assert f"right grasp in {100 * g['accuracy']:.0f} % of the 32 windows of 250 ms" in said
    assert "Primitive_" not in said and "MAP" not in said
    rows = open(os.path.join(session, "models", "grasp-infer-run-002.csv")).read().splitlines()
    assert rows[0].startswith("t_ns,truth,map,p_") and len(rows) == 33


def test_grasp_scenario_on_one_run_splits_it(tmp_path):
    session = write_session(tmp_path, "grasp", {"tekscan": "tekscan/pressure"}, 16.0, runs=1)
    text = io.StringIO()
    plots = run_on_session(session, "grasp", out=text)
    assert_pngs(plots, ["grasp-sequence.png", "grasp-confusion.png"])
    g = summary(session)["grasp"]
    assert "first half" in g["how"] and g["test_windows"] == 32
    assert g["accuracy"] >= 0.7


def test_softness_scenario_on_written_runs(tmp_path):
    session = write_session(tmp_path, "softness", {"tekscan": "tekscan/pressure", "polhemus": "polhemus/pose"},
                            RECOMMENDED_RUN_S["softness"])
    plots = run_on_session(session, "softness", out=io.StringIO())
    assert_pngs(plots, ["softness-presses.png", "softness-loo.png", "haptic-map.png"])
    s = summary(session)["softness"]
    assert set(s["per_material"]) == {"soft", "hard"} and min(s["per_material"].values()) >= 5
    assert s["leave_one_out"]["accuracy"] >= 0.85
    m = s["map"]
    assert m["explored"] >= 6 and m["explored_correct"] >= 0.75 * m["explored"]
    assert m["decided_correct_after_extrapolation"] >= 0.75 * m["decided_after_extrapolation"]
    truth = np.array(m["truth"])
    assert truth.shape == (4, 8) and set(np.unique(truth)) == {0, 1}
    from acq_models.softness import SoftnessModel, read_presses

    presses = read_presses(os.path.join(session, "models", "softness-presses.csv"))
    assert len(presses) == s["presses"]
    model = SoftnessModel.load(os.path.join(session, "models", "softness-model.json"))
    n1 = dict(zip(model.materials, model.mu_N[:, 0]))
    assert n1["hard"] > 4 * n1["soft"]


def test_softness_on_too_little_data_says_what_is_missing(tmp_path):
    devices = {"tekscan": "tekscan/pressure", "polhemus": "polhemus/pose"}
    session = write_session(tmp_path, "softness", devices, 2.5, runs=1)
    text = io.StringIO()
    plots = run_on_session(session, "softness", out=text)
    skipped = {s["part"]: s["why"] for s in summary(session)["skipped"]}
    assert "softness leave-one-out" in skipped and "3 presses per material" in skipped["softness leave-one-out"]
    assert "softness-loo.png" not in [os.path.basename(p) for p in plots]
    assert "leave-one-out skipped" in text.getvalue()


def test_the_default_path_on_written_runs(tmp_path):
    from acq_synthetic.signals import SignalSource

    for k in (1, 2):
        os.makedirs(tmp_path / f"run-{k:03d}")
        write_recording(tmp_path / f"run-{k:03d}" / "tekscan.mcap", SignalSource("tekscan"), "tekscan",
                        {"tekscan/pressure": 500.0}, 3.0, client_id="tekscan")
    text = io.StringIO()
    plots = run_on_session(str(tmp_path), out=text)
    assert_pngs(plots, ["grasp-run-001.png", "grasp-run-002.png"])
    s = summary(str(tmp_path))
    assert s["grasp"]["runs"]["1"]["windows"] == 6
    assert sum(s["grasp"]["runs"]["1"]["map_share"].values()) == pytest.approx(1.0, abs=0.01)
    assert [x["part"] for x in s["skipped"]] == ["softness"]
    assert "no run with both" in text.getvalue()
    assert re.search(r"grasp, run 1: recognised [a-z ]+ \d+ %.* of the time \(6 windows of 500 ms\)", text.getvalue())


def test_nothing_raises_out_of_the_models(tmp_path):
    text = io.StringIO()
    assert run_on_session(str(tmp_path / "missing"), out=text) == []
    assert "models skipped" in text.getvalue() and "not a session folder" in text.getvalue()
    session = write_session(tmp_path / "s", "softness", {"polhemus": "polhemus/pose"}, 1.0, runs=1)
    text = io.StringIO()
    assert run_on_session(session, "grasp", out=text) == []
    assert "no recording with tekscan/pressure" in text.getvalue()
    text = io.StringIO()
    assert run_on_session(session, "juggling", out=text) == []
    assert "unknown scenario" in text.getvalue()
    # a cut file: the intact samples are used and the problem is listed
    src = tmp_path / "g"
    write_session(src, "grasp", {"tekscan": "tekscan/pressure"}, 16.0, runs=1)
    path = src / "run-001" / "tekscan.mcap"
    data = path.read_bytes()
    path.write_bytes(data[: int(len(data) * 0.6)])
    text = io.StringIO()
    plots = run_on_session(str(src), "grasp", out=text)
    s = summary(str(src))
    assert s["problems"] and "tekscan" in s["problems"][0]
    assert plots and 0 < s["grasp"]["test_windows"] < 32


# --- sessions recorded by the real lab -------------------------------------------------------
def record_lab(folder, scenario, seconds, runs=2):
    from replay.lab import LocalLab

    sources = scenario_sources(scenario)
    with LocalLab(str(folder), devices=tuple(sources), sources=sources) as lab:
        for k in range(runs):
            lab.record(seconds, name=f"{scenario}-{k + 1}")
        lab.collect()
        return lab.session_dir


@pytest.mark.slow
def test_grasp_scenario_through_the_lab(tmp_path, capsys):
    # trained on two runs, inferred on the third: trained on one run, which primitives its windows
    # held depended on when it started in the ever-running world (accuracy 0.66-0.97 over 13 runs;
    # with two training runs 0.81-0.91 over 10, half of them with two busy processes)
    session = record_lab(tmp_path, "grasp", RECOMMENDED_RUN_S["grasp"], runs=3)
    plots = run_on_session(session, "grasp", out=io.StringIO())
    assert_pngs(plots, ["grasp-sequence.png", "grasp-confusion.png", "grasp-glove.png"])
    g = summary(session)["grasp"]
    with capsys.disabled():
        print(f"\ngrasp scenario through the lab, {g['how']}\n{g['confusion_text']}")
    assert g["missing_from_training"] == []
    assert g["test_windows"] >= 30
    assert g["accuracy"] >= 0.7 and g["accuracy_one_primitive"] >= 0.8
    assert g["glove"]["correlation"] > 0.9


@pytest.mark.slow
def test_softness_scenario_through_the_lab(tmp_path, capsys):
    session = record_lab(tmp_path, "softness", RECOMMENDED_RUN_S["softness"])
    plots = run_on_session(session, "softness", out=io.StringIO())
    assert_pngs(plots, ["softness-presses.png", "softness-loo.png", "haptic-map.png"])
    s = summary(session)["softness"]
    with capsys.disabled():
        print(f"\nsoftness scenario through the lab: {s['per_material']}\n{s['leave_one_out']['confusion_text']}\n"
              f"map: {s['map']['explored_correct']}/{s['map']['explored']} explored cells right")
    assert set(s["per_material"]) == {"soft", "hard"} and min(s["per_material"].values()) >= 5
    assert s["leave_one_out"]["accuracy"] >= 0.8
    assert s["map"]["explored_correct"] >= 0.75 * s["map"]["explored"]


@pytest.mark.slow
def test_the_default_demo_runs_the_models(tmp_path):
    from replay.demo import run_demo

    text = io.StringIO()
    result = run_demo(str(tmp_path), seconds=2.0, runs=1, devices=("tekscan", "polhemus"), models=True, out=text)
    assert_pngs(result.plots, ["grasp-run-001.png"])
    s = summary(result.session_dir)
    assert s["grasp"]["runs"]["1"]["windows"] == 4
    assert [x["part"] for x in s["skipped"]] == ["softness"]
    assert "no fingertip presses" in s["skipped"][0]["why"]
    assert "plot: " in text.getvalue()
