"""Grasp-primitive and task models: each step against hand-computed values, and bad input."""

import json

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from acq_common.errors import ModelError, ModelFileError, NotEnoughDataError
from acq_models.grasp import (
    GraspModel,
    WindowTable,
    discretise,
    normalise_label,
    window_means,
    windows_from_recording,
    windows_from_stream,
)
from acq_models.tasks import TaskModel, collapse_repeats
from formats.regions import FingertipPad, RegionTable

MS = 1_000_000


# --- tables -----------------------------------------------------------------------
def test_shipped_region_table_covers_360_elements_in_15_regions():
    table = RegionTable.load()
    assert table.n_regions == 15
    assert (table.region_of >= 0).sum() == 360
    assert table.region_of[360] == -1
    assert table.columns[0] == "r1" and table.columns[-1] == "r15"


def test_shipped_pad_is_4x4_inside_index_distal():
    pad = FingertipPad.load()
    regions = RegionTable.load()
    assert pad.elements.shape == (4, 4)
    assert set(regions.region_of[pad.elements.ravel()]) == {regions.names.index("index_distal")}
    assert pad.element_area_cm2 == pytest.approx(1 / 6.2)


def _region_file(tmp_path, regions, unassigned=()):
    path = tmp_path / "regions.json"
    path.write_text(json.dumps({"kind": "handle.grasp_regions", "stream": "tekscan/pressure", "regions": regions}))
    return path


def test_region_means_by_hand(tmp_path):
    path = _region_file(tmp_path, [{"id": 2, "name": "b", "elements": [2, 3, 4]}, {"id": 1, "name": "a", "elements": [0, 1]}])
    table = RegionTable.load(path)
    assert table.names == ("a", "b")  # ordered by id
    vals = np.zeros((2, 361))
    vals[0, :5] = [10, 20, 30, 60, 90]
    vals[1, :5] = [0, 0, 255, 0, 0]
    np.testing.assert_allclose(table.region_means(vals), [[15.0, 60.0], [0.0, 85.0]])


@pytest.mark.parametrize(
    "regions, message",
    [
        ([{"id": 1, "name": "a", "elements": [0, 1]}, {"id": 2, "name": "b", "elements": [1]}], "listed twice"),
        ([{"id": 1, "name": "a", "elements": [361]}], "out of range"),
        ([{"id": 1, "name": "a", "elements": []}], "no elements"),
        ([{"id": 1, "elements": [1]}], "malformed"),
    ],
)
def test_bad_region_tables(tmp_path, regions, message):
    with pytest.raises(ModelFileError, match=message):
        RegionTable.load(_region_file(tmp_path, regions))


def test_region_table_not_json_or_wrong_kind(tmp_path):
    bad = tmp_path / "bad.json"
    bad.write_text("{ not json")
    with pytest.raises(ModelFileError, match="not valid JSON"):
        RegionTable.load(bad)
    bad.write_text(json.dumps({"kind": "something"}))
    with pytest.raises(ModelFileError, match="not a grasp_regions table"):
        RegionTable.load(bad)
    with pytest.raises(ModelFileError, match="cannot read"):
        RegionTable.load(tmp_path / "missing.json")


# --- windows -----------------------------------------------------------------------
def test_window_means_by_hand():
    t = np.array([0, 100, 200, 300, 600, 700, 800, 1600]) * MS + 5_000
    v = np.array([[1], [2], [6], [3], [10], [20], [30], [7]])
    start, means, counts = window_means(t, v, window_ms=500)
    # windows [0,500) 4 samples, [500,1000) 3, [1500,2000) 1 (< 0.5 x median 3 -> dropped)
    np.testing.assert_array_equal(start, np.array([0, 500]) * MS + 5_000)
    np.testing.assert_allclose(means[:, 0], [3.0, 20.0])
    np.testing.assert_array_equal(counts, [4, 3])
    start, _, counts = window_means(t, v, window_ms=500, min_fill=0)
    np.testing.assert_array_equal(start, np.array([0, 500, 1500]) * MS + 5_000)  # the gap [1000,1500) has no window


def test_window_means_sorts_unsorted_times():
    t = np.array([600, 0, 100]) * MS
    _, means, _ = window_means(t, np.array([[9], [1], [3]]), window_ms=500, min_fill=0)
    np.testing.assert_allclose(means[:, 0], [2.0, 9.0])


def test_window_degenerate_input():
    with pytest.raises(NotEnoughDataError):
        window_means(np.array([], np.int64), np.zeros((0, 361)))
    with pytest.raises(ModelError, match="positive"):
        window_means(np.array([0]), np.zeros((1, 3)), window_ms=0)


def test_windows_of_a_recording_without_tekscan():
    from formats import Header, Recording

    rec = Recording(path="glove.xml", format="xml", header=Header(device="cyberglove", streams=["cyberglove/joints"]))
    with pytest.raises(NotEnoughDataError, match="no tekscan/pressure"):
        windows_from_recording(rec)


def test_discretise_boundaries():
    h = np.array([0, 10, 10.01, 11, 190, 190.5, 191, 255])
    np.testing.assert_array_equal(discretise(h), [0, 0, 1, 1, 1, 2, 2, 2])
    with pytest.raises(ModelError):
        discretise(h, (190, 10))


def test_labels_normalise():
    assert [normalise_label(x) for x in ("P3", "p3", "3", "Primitive_3", " primitive3 ", "grasp")] == ["Primitive_3"] * 5 + ["grasp"]


def test_window_table_csv_round_trip(tmp_path):
    table = WindowTable(np.array([5, 6]), np.array([[1.25, 200.0], [0.0, 11.5]]), ["P1", "Primitive_7"])
    table.to_csv(tmp_path / "t.csv")
    back = WindowTable.from_csv(tmp_path / "t.csv")
    np.testing.assert_array_equal(back.t_ns, [5, 6])
    np.testing.assert_allclose(back.means, table.means)
    assert back.labels == ["Primitive_1", "Primitive_7"]
    np.testing.assert_array_equal(back.levels(), [[0, 2], [0, 1]])


@pytest.mark.parametrize(
    "text, message",
    [
        ("", "not a window table"),
        ("a,b\n1,2\n", "not a window table"),
        ("t_ns,r2,r1\n1,2,3\n", "r1..rN in order"),
        ("t_ns,r1\n1,2\nx,3\n", "line 3"),
        ("t_ns,r1\n1,2\n2,300\n", "within 0..255"),
        ("t_ns,r1\n1\n", "line 2"),
    ],
)
def test_garbage_window_tables(tmp_path, text, message):
    path = tmp_path / "bad.csv"
    path.write_text(text)
    with pytest.raises(ModelFileError, match=message):
        WindowTable.from_csv(path)


# --- the model ------------------------------------------------------------------------
def test_laplace_histograms_by_hand():
    levels = np.array([[2, 0], [2, 1], [0, 1], [1, 1]])
    model = GraspModel.train(levels, ["A", "A", "A", "B"], alpha=1.0)
    assert model.classes == ("A", "B")
    # class A, region 0: levels 2, 2, 0 -> (1+1, 0+1, 2+1) / (3+3)
    np.testing.assert_allclose(model.likelihood[0, 0], [2 / 6, 1 / 6, 3 / 6])
    np.testing.assert_allclose(model.likelihood[1, 1], [1 / 4, 2 / 4, 1 / 4])
    # posterior of window (2, 1): A: 3/6 * 3/6, B: 1/4 * 2/4, uniform prior
    pa, pb = 0.25, 0.125
    np.testing.assert_allclose(model.posterior(np.array([[2, 1]]))[0], [pa / (pa + pb), pb / (pa + pb)])
    assert model.predict(np.array([[2, 1], [1, 1]])) == ["A", "B"]


def test_configured_prior_changes_the_decision():
    levels = np.array([[2, 0], [2, 1], [0, 1], [1, 1]])
    labels = ["A", "A", "A", "B"]
    uniform = GraspModel.train(levels, labels)
    assert uniform.predict(np.array([[2, 1]])) == ["A"]
    weighted = GraspModel.train(levels, labels, prior={"B": 5.0})  # A weighs 1
    np.testing.assert_allclose(weighted.prior, [1 / 6, 5 / 6])
    assert weighted.predict(np.array([[2, 1]])) == ["B"]
    with pytest.raises(ModelError, match="unknown classes"):
        GraspModel.train(levels, labels, prior={"C": 1.0})
    with pytest.raises(ModelError, match="positive"):
        GraspModel.train(levels, labels, prior=[1.0, 0.0])


def test_log_space_survives_many_regions():
    rng = np.random.default_rng(0)
    levels = rng.integers(0, 3, size=(400, 1000))
    labels = ["A"] * 200 + ["B"] * 200
    model = GraspModel.train(levels, labels, alpha=0.01)
    post = model.posterior(levels)
    assert np.all(np.isfinite(post))
    np.testing.assert_allclose(post.sum(axis=1), 1.0)


@settings(max_examples=40, deadline=None)
@given(st.integers(1, 30), st.integers(0, 2**31 - 1), st.floats(0.05, 5.0))
def test_posterior_is_normalised_and_map_is_argmax(n, seed, alpha):
    rng = np.random.default_rng(seed)
    levels = rng.integers(0, 3, size=(n, 15))
    labels = [f"Primitive_{k}" for k in rng.integers(1, 8, size=n)]
    model = GraspModel.train(levels, labels, alpha=alpha)
    test = rng.integers(0, 3, size=(10, 15))
    post = model.posterior(test)
    np.testing.assert_allclose(post.sum(axis=1), 1.0)
    assert np.all(post > 0)  # smoothing: nothing is impossible
    ll = model.log_likelihood(test) + np.log(model.prior)
    assert model.predict(test) == [model.classes[i] for i in np.argmax(ll, axis=1)]


def test_model_errors():
    with pytest.raises(NotEnoughDataError):
        GraspModel.train(np.zeros((0, 15), int), [])
    with pytest.raises(ModelError, match="labels for"):
        GraspModel.train(np.zeros((2, 15), int), ["P1"])
    with pytest.raises(ModelError, match="positive"):
        GraspModel.train(np.zeros((2, 15), int), ["P1", "P2"], alpha=0)
    model = GraspModel.train(np.zeros((2, 15), int), ["P1", "P2"])
    with pytest.raises(ModelError, match="15 regions"):
        model.posterior(np.zeros((1, 14), int))
    with pytest.raises(ModelError, match="0, 1 or 2"):
        model.posterior(np.full((1, 15), 3))


def test_model_file_round_trip_and_garbage(tmp_path):
    model = GraspModel.train(np.array([[2, 0], [0, 1]]), ["P1", "P7"], alpha=0.5, prior=[1, 3])
    model.save(tmp_path / "g.json")
    back = GraspModel.load(tmp_path / "g.json")
    assert back.classes == ("Primitive_1", "Primitive_7")
    np.testing.assert_allclose(back.likelihood, model.likelihood)
    np.testing.assert_allclose(back.prior, [0.25, 0.75])
    (tmp_path / "bad.json").write_text('{"kind": "handle.grasp_model", "classes": ["a"]}')
    with pytest.raises(ModelFileError, match="malformed"):
        GraspModel.load(tmp_path / "bad.json")
    (tmp_path / "bad.json").write_text("[1, 2")
    with pytest.raises(ModelFileError, match="not valid JSON"):
        GraspModel.load(tmp_path / "bad.json")


def test_windows_from_stream_end_to_end_values():
    t = np.arange(0, 1000, 2) * MS
    v = np.zeros((len(t), 361), np.uint8)
    v[:, 0:16] = 200  # thumb distal high
    v[: len(t) // 2, 16:36] = 50  # thumb proximal low in the first window only
    table = windows_from_stream(t, v, label="P1")
    np.testing.assert_allclose(table.means[:, :2], [[200, 50], [200, 0]])
    np.testing.assert_array_equal(table.levels()[:, :3], [[2, 1, 0], [2, 0, 0]])
    assert table.labels == ["Primitive_1", "Primitive_1"]


# --- tasks -------------------------------------------------------------------------------
def test_transition_matrix_by_hand():
    states = ("a", "b")
    model = TaskModel.train({"T": [["a", "a", "b"], ["b", "a"]]}, states=states, alpha=1.0)
    # transitions: a->a 1, a->b 1, b->a 1 ; smoothed rows: a: (2, 2)/4, b: (2, 1)/3
    np.testing.assert_allclose(model.transitions[0], [[0.5, 0.5], [2 / 3, 1 / 3]])
    # initial: a 1, b 1 -> (2, 2)/4
    np.testing.assert_allclose(model.initial[0], [0.5, 0.5])
    np.testing.assert_allclose(model.log_likelihood(["b", "b"]), [np.log(0.5) + np.log(1 / 3)])


def test_task_classification_and_collapse():
    demos = {"cycle": [["a", "b", "c"] * 4], "hold": [["a"] * 6 + ["b"] * 6]}
    model = TaskModel.train(demos, states=("a", "b", "c"))
    assert model.classify(["a", "b", "c", "a", "b"])[0] == "cycle"
    assert model.classify(["a", "a", "a", "b", "b"])[0] == "hold"
    post = model.classify(["a", "a", "b"])[1]
    assert post.sum() == pytest.approx(1.0)
    assert collapse_repeats(["a", "a", "b", "b", "a"]) == ["a", "b", "a"]
    collapsed = TaskModel.train(demos, states=("a", "b", "c"), collapse=True)
    assert collapsed.transition_counts[1].sum() == 1  # hold: a -> b only


def test_task_model_errors(tmp_path):
    with pytest.raises(NotEnoughDataError):
        TaskModel.train({})
    with pytest.raises(NotEnoughDataError, match="non-empty"):
        TaskModel.train({"T": [[]]})
    model = TaskModel.train({"T": [["P1", "P7"]]})
    with pytest.raises(ModelError, match="not in the task model"):
        model.classify(["Primitive_9"])
    with pytest.raises(NotEnoughDataError, match="empty"):
        model.classify([])
    model.save(tmp_path / "t.json")
    assert TaskModel.load(tmp_path / "t.json").tasks == ("T",)
    (tmp_path / "g.json").write_text('{"kind": "handle.grasp_model"}')
    with pytest.raises(ModelFileError, match="not a task model"):
        TaskModel.load(tmp_path / "g.json")


# --- the simulated scenario -------------------------------------------------------------------
def test_grasp_scenario_regions_and_glove_follow_the_primitives():
    from acq_models.grasp import discretise
    from acq_synthetic.scenarios import PRIMITIVE_PATTERNS, GraspScenario
    from formats.regions import PRIMITIVES

    scenario = GraspScenario([(p, 1.0) for p in PRIMITIVES], seed=3, flip=0.0, ramp_s=0.0)
    t = np.arange(0, scenario.duration_s, 0.002)
    tac = scenario.block("tekscan/pressure", t)
    glove = scenario.block("cyberglove/joints", t)
    assert tac.dtype == np.uint8 and tac.shape == (len(t), 361)
    assert glove.dtype == np.uint8 and glove.shape == (len(t), 22) and glove.min() >= 1 and glove.max() <= 254
    table = windows_from_stream((t * 1e9).astype(np.int64), tac, window_ms=1000)
    np.testing.assert_array_equal(table.levels(), [PRIMITIVE_PATTERNS[p] for p in PRIMITIVES])
    assert scenario.labels_at([0.5, 6.5]) == ["Primitive_1", "Primitive_7"]
    # fingers in contact are flexed: index MCP flexes in the power grasp, not with no contact
    index_mcp = 4
    power, none = glove[(t > 2.1) & (t < 2.9), index_mcp].mean(), glove[t > 6.1, index_mcp].mean()
    assert power > none + 50
    assert discretise(table.means).shape == (7, 15)
    with pytest.raises(ValueError):
        GraspScenario([("Primitive_9", 1.0)])
