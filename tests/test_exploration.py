"""Active exploration: each term on small hand-made grids, ICP on known shapes, Gamma,
the layout files, the perception test against the thesis's tables, determinism and the CLI."""

from __future__ import annotations

import json

import numpy as np
import pytest

from acq_common.errors import ModelError
from acq_models.exploration.beta import beta_logpdf
from acq_models.exploration.experiments import perception_test, simulate
from acq_models.exploration.icp import icp, match_templates, rotation, shape_posterior
from acq_models.exploration.inhibition import inhibition
from acq_models.exploration.loop import GammaTracker, grid_for
from acq_models.exploration.perception import FeatureModel
from acq_models.exploration.saliency import saliency
from acq_models.exploration.shape_prior import shape_factor
from acq_models.exploration.target import TERMS, TargetConfig, decide, parse_terms
from acq_models.exploration.uncertainty import uncertainty
from acq_synthetic.exploration_world import (
    MATERIALS,
    WorldError,
    layout_from_dict,
    load_layout,
)

LAYOUT = load_layout()


# --- the world ------------------------------------------------------------------------
def test_default_layout_cells_and_borders():
    assert LAYOUT.shape == (60, 30)
    counts = {m: int((LAYOUT.truth == i).sum()) for i, m in enumerate(LAYOUT.materials)}
    assert counts["silicone"] == 320 and counts["plush_toy"] == 222 and counts["wood"] == 1800 - 542
    borders = {t: int(LAYOUT.border_cells(LAYOUT.task_material(t)).sum()) for t in ("T1", "T2", "T3")}
    assert borders == {"T1": 60, "T2": 68, "T3": 136}
    assert LAYOUT.diagonal_cm == pytest.approx(np.hypot(30, 60))
    assert sorted(LAYOUT.templates) == ["rectangle", "triangle"]
    for pts in LAYOUT.templates.values():
        assert pts.shape == (50, 2) and np.allclose(pts.mean(axis=0), 0)


def _doc(**over):
    doc = {"kind": "handle.exploration_layout", "materials": ["wood", "silicone"], "cell_cm": 1, "size_cm": [4, 3], "background": "wood",
           "regions": [{"material": "silicone", "polygon_cm": [[2, 0], [4, 0], [4, 3], [2, 3]]}],
           "templates": [{"name": "box", "points": 8, "polygon_cm": [[0, 0], [2, 0], [2, 3], [0, 3]]}], "tasks": {"A": "silicone"}}
    doc.update(over)
    return doc


def test_small_layout_by_hand():
    lay = layout_from_dict(_doc())
    assert lay.truth.tolist() == [[0, 0, 1, 1]] * 3
    assert lay.border_cells(1).astype(int).tolist() == [[0, 0, 1, 0]] * 3  # the workspace edge is no border
    assert lay.border_cells(0).astype(int).tolist() == [[0, 1, 0, 0]] * 3


@pytest.mark.parametrize("over, words", [
    ({"kind": "other"}, "not an exploration layout"),
    ({"materials": ["wood", "unobtainium"]}, "no texture/compliance features for material(s) unobtainium"),
    ({"background": "brick"}, "background 'brick'"),
    ({"size_cm": [4.5, 3]}, "whole number"),
    ({"cell_cm": "1"}, "'cell_cm' missing or not a int or float"),
    ({"regions": [{"material": "silicone", "polygon_cm": [[10, 10], [11, 10], [11, 11]]}]}, "contains no cell centre"),
    ({"tasks": {"A": "brick"}}, "task A follows 'brick'"),
])
def test_layout_errors_are_clear(over, words):
    with pytest.raises(WorldError) as info:
        layout_from_dict(_doc(**over), "lab.json")
    assert words in str(info.value) and "lab.json" in str(info.value)


def test_layout_file_errors(tmp_path):
    with pytest.raises(WorldError, match="cannot read the layout"):
        load_layout(tmp_path / "missing.json")
    bad = tmp_path / "bad.json"
    bad.write_text("{")
    with pytest.raises(WorldError, match="not valid JSON"):
        load_layout(bad)
    with pytest.raises(WorldError, match="unknown task 'T9'"):
        LAYOUT.task_material("T9")


# --- perception -----------------------------------------------------------------------
def test_grid_matches_layout_and_fused_samples_are_the_normalised_product():
    grid = grid_for(LAYOUT)
    assert grid.shape == (60, 30)
    model = FeatureModel.standard()
    z = np.array([[600.0, 300.0], [700.0, 340.0], [650.0, 2.0], [90.0, 990.0], [700.0, 3.0]])
    ll = model.log_likelihood(z[:, 0], z[:, 1])
    for e, c in z:
        grid.update(12.5, 40.5, model.log_likelihood(e, c))
    expected = np.exp(ll.sum(axis=0) - ll.sum(axis=0).max())
    assert np.allclose(grid.posterior[40, 12], expected / expected.sum())
    assert grid.presses[40, 12] == 5 and grid.explored.sum() == 1


def test_likelihood_by_hand():
    model = FeatureModel(("a", "b"), np.array([[0.0, 1.0, 0.0, 2.0], [1.0, 1.0, 4.0, 2.0]]))
    ll = model.log_likelihood(1.0, 0.0)[0]
    # a: N(1; 0, 1) N(0; 0, 2); b: N(1; 1, 1) N(0; 4, 2)
    norm = -np.log(2 * np.pi) - np.log(2.0)
    assert ll == pytest.approx([norm - 0.5, norm - 2.0])


def test_perception_test_reproduces_the_thesis_tables():
    t73 = np.array([243, 176, 146, 371, 397, 257, 340, 381, 270, 201])
    t74 = np.array([331, 316, 337, 399, 400, 397, 400, 400, 362, 305])
    c1 = perception_test(MATERIALS, runs=400, samples=1, seed=11)
    c5 = perception_test(MATERIALS, runs=400, samples=5, seed=11)
    assert (c1.sum(axis=1) == 400).all() and (c5.sum(axis=1) == 400).all()
    assert 0.66 <= np.trace(c1) / 4000 <= 0.73 and 0.89 <= np.trace(c5) / 4000 <= 0.94
    assert np.abs(np.diag(c1) - t73).max() <= 45 and np.abs(np.diag(c5) - t74).max() <= 40
    brick, wood = MATERIALS.index("brick"), MATERIALS.index("wood")
    for c in (c1, c5):
        off = c - np.diag(np.diag(c))
        assert off[brick].argmax() == wood and off[wood].argmax() == brick
    noisy = perception_test(MATERIALS, runs=400, samples=1, noise_frac=1.0, seed=11)
    quiet = perception_test(MATERIALS, runs=400, samples=1, noise_frac=0.25, seed=11)
    assert np.trace(quiet) > np.trace(c1) > np.trace(noisy)


# --- the terms --------------------------------------------------------------------------
def test_beta_densities_at_one_half():
    for (a, b), value in {(3, 1): 0.75, (4, 1): 0.5, (1, 2.5): 0.8839, (1, 4.5): 0.3977}.items():
        assert np.exp(beta_logpdf(0.5, a, b)) == pytest.approx(value, abs=1e-4)
    assert np.isfinite(beta_logpdf(np.array([0.0, 1.0]), 3, 1)).all()  # clipped, never -inf


def test_inhibition_reference_values():
    d_cm = np.array([0, 0.5, 1, np.sqrt(2), 2, 5, 10, 20, 30])
    expected = [1, 0.031, 0.082, 0.124, 0.182, 0.434, 0.709, 0.937, 0.991]
    assert inhibition(d_cm, np.hypot(30, 60)) == pytest.approx(expected, abs=1e-3)
    with pytest.raises(ModelError):
        inhibition(d_cm, 0.0)


def test_uncertainty_by_hand():
    p = np.array([[0.25] * 4, [1, 0, 0, 0], [0.5, 0.5, 0, 0]])
    assert uncertainty(p) == pytest.approx([1.0, 0.0, 0.5])


def test_saliency_step_constant_and_single_cell():
    omega = np.zeros((5, 6))
    omega[:, 3:] = 1.0
    everything = np.ones((5, 6), bool)
    expected = np.zeros((5, 6))
    expected[:, 2:4] = 1.0
    assert saliency(omega, everything) == pytest.approx(expected)
    assert saliency(np.full((4, 4), 0.7), np.ones((4, 4), bool)) == pytest.approx(np.zeros((4, 4)))
    one = np.zeros((4, 4), bool)
    one[1, 2] = True
    omega = np.full((4, 4), 0.1)
    omega[1, 2] = 1.0
    assert saliency(omega, one) == pytest.approx(np.zeros((4, 4)))
    # literal: the explored cell's right neighbour sees 1 on its left: |(.1+.2+.1) - (.1+2+.1)| / 4 = 0.45
    assert saliency(omega, one, mode="literal")[1, 3] == pytest.approx(0.45)


def test_masked_saliency_fills_unexplored_neighbours_by_hand():
    omega = np.array([[0.1, 0.1, 0.1], [0.0, 0.1, 1.0], [0.1, 0.1, 0.1]])
    explored = np.zeros((3, 3), bool)
    explored[1, 0] = explored[1, 2] = True
    # centre window: explored 0 and 1, every other cell takes their mean 0.5:
    # s_x = -0.5 + 0.5 - 2*0 + 2*1 - 0.5 + 0.5 = 2, s_y = 0  -> S = 2 / 4
    s = saliency(omega, explored)
    assert s[1, 1] == pytest.approx(0.5)
    with pytest.raises(ModelError, match="saliency mode"):
        saliency(omega, explored, mode="fancy")


def test_icp_recovers_a_rotated_shifted_triangle_exactly():
    tri = LAYOUT.templates["triangle"]
    path = tri @ rotation(np.radians(10.0)).T + np.array([12.0, 30.0])
    fit = icp(path, tri)
    assert fit.rms < 1e-6
    assert np.degrees(np.arctan2(fit.R[1, 0], fit.R[0, 0])) == pytest.approx(10.0, abs=1e-4)
    assert fit.t == pytest.approx([12.0, 30.0], abs=1e-5)
    assert fit.history.max() <= fit.history[0] + 1e-12


@pytest.mark.parametrize("name", ["triangle", "rectangle"])
def test_icp_on_half_an_outline(name):
    pts = LAYOUT.templates[name]
    half = pts[:25] @ rotation(0.3).T + np.array([4.0, -2.0])
    fit = icp(half, pts)
    assert fit.rms < 1.0
    assert np.all(np.diff(fit.history) <= 1e-9)  # point-to-point ICP never raises its RMS


def test_shape_posterior_and_match():
    assert shape_posterior(np.array([0.2, 0.5])) == pytest.approx(np.array([0.8**3.5, 0.5**3.5]) / (0.8**3.5 + 0.5**3.5))
    tri = LAYOUT.templates["triangle"]
    m = match_templates(tri[::3] + np.array([15.0, 43.0]), LAYOUT.templates)
    assert m.names == ("triangle", "rectangle")
    assert m.errors[0] < m.errors[1] and m.posterior[0] > 0.5
    assert m.registered[0].mean(axis=0) == pytest.approx([15.0, 43.0], abs=0.5)


def test_shape_factor_by_hand():
    cells = np.array([[0.0, 0.0], [1.5, 0.0], [50.0, 0.0]])
    f = shape_factor(cells, [np.array([[0.0, 0.0]])], np.array([1.0]))
    # one Gaussian at the origin, sigma 1.5: exp(-0.5) at one sigma; F = 0.5 g/max + 0.5
    assert f == pytest.approx([1.0, 0.5 * np.exp(-0.5) + 0.5, 0.5], abs=1e-9)


def test_gamma_by_hand():
    centres = np.array([[0.5, 0.5], [1.5, 0.5], [2.5, 0.5], [3.5, 0.5]])
    g = GammaTracker(centres, np.array([True, False, False, True]))
    assert g.visit(1) == pytest.approx(1 + 2)
    assert g.visit(2) == pytest.approx(1 + 1)
    assert g.visit(1) == pytest.approx(2)  # never rises
    assert g.visit(3) == pytest.approx(1)
    assert g.visit(0) == 0.0  # V covers B
    assert g.to_border(2) == pytest.approx(1.0)


# --- the target policy --------------------------------------------------------------
def _state():
    rng = np.random.default_rng(3)
    post = rng.dirichlet(np.ones(10), size=(60, 30))
    explored = rng.random((60, 30)) < 0.2
    post[~explored] = 0.1
    centres = LAYOUT.centres()
    path = centres[np.flatnonzero(explored.ravel())[:8]]
    return post, explored, path, centres


def test_each_ablation_removes_exactly_one_term():
    post, explored, path, centres = _state()
    args = (post, explored, 437, path, centres, LAYOUT.templates, LAYOUT.task_material("T2"), LAYOUT.diagonal_cm)
    full = decide(*args, TargetConfig())
    maps = {"I": full.inhibition, "U": full.uncertainty, "S": full.saliency, "R": full.shape}
    assert all(v is not None for v in maps.values())
    logs = {"I": beta_logpdf(full.inhibition, 1, 2.5), "U": beta_logpdf(full.uncertainty, 4, 1),
            "S": beta_logpdf(full.saliency, 3, 1), "R": np.log(full.shape)}
    assert full.score == pytest.approx(sum(logs.values()))
    for term in TERMS:
        part = decide(*args, TargetConfig.without([term]))
        assert [k for k in TERMS if getattr(part, {"I": "inhibition", "U": "uncertainty", "S": "saliency", "R": "shape"}[k]) is None] == [term]
        assert part.score == pytest.approx(full.score - logs[term])
        assert part.next_cell == int(np.argmax(part.score))
    assert full.attention.sum() == pytest.approx(1.0)


def test_first_index_ties_and_terms():
    post = np.full((3, 4, 10), 0.1)
    explored = np.zeros((3, 4), bool)
    centres = np.column_stack([np.tile(np.arange(4) + 0.5, 3), np.repeat(np.arange(3) + 0.5, 4)])
    d = decide(post, explored, 5, centres[[5]], centres, {}, 7, 5.0, TargetConfig.without(["I"]))
    assert d.next_cell == 0  # every cell equal: the first in row-major order
    d = decide(post, explored, 0, centres[[0]], centres, {}, 7, 5.0, TargetConfig(ties="random"), np.random.default_rng(1))
    assert d.next_cell != 0  # the current cell is fully inhibited
    assert parse_terms(["u", "shape"]) == {"U", "R"}
    with pytest.raises(ModelError, match="unknown term 'X'"):
        parse_terms(["X"])


# --- runs -----------------------------------------------------------------------------
def test_seeded_runs_reproduce_exactly_and_gamma_never_rises():
    a = simulate(LAYOUT, "T1", TargetConfig(), runs=2, iterations=15, seed=5)
    b = simulate(LAYOUT, "T1", TargetConfig(), runs=2, iterations=15, seed=5)
    c = simulate(LAYOUT, "T1", TargetConfig(), runs=2, iterations=15, seed=6)
    assert all((x.path == y.path).all() for x, y in zip(a.runs, b.runs))
    assert a.summary() == b.summary()
    assert a.summary()["gamma_mean"] != c.summary()["gamma_mean"]
    for r in a.runs:
        assert len(r.path) == 16 and len(r.gamma) == 16
        assert np.all(np.diff(r.gamma) <= 1e-9)


def test_cli_simulate_and_perception_json(capsys, tmp_path):
    from acq_console.main import main

    assert main(["explore", "simulate", "--task", "T2", "--runs", "2", "--iterations", "6", "--seed", "1", "--without", "U", "--json"]) == 0
    out = json.loads(capsys.readouterr().out)
    assert len(out["gamma_mean"]) == len(out["gamma_sem"]) == 7 and out["without"] == ["U"]
    assert 0 <= out["border_share"] <= 1 and 1 <= out["distinct_cells"] <= 7 and out["runs"] == 2
    layout = tmp_path / "lab.json"
    layout.write_text(json.dumps(_doc()))
    assert main(["explore", "simulate", "--task", "A", "--runs", "1", "--iterations", "5", "--layout", str(layout), "--json"]) == 0
    out = json.loads(capsys.readouterr().out)
    assert out["border_cells"] == 3 and out["materials"] == ["wood", "silicone"]
    assert main(["explore", "perception", "--samples", "5", "--runs", "40", "--json"]) == 0
    out = json.loads(capsys.readouterr().out)
    conf = np.array(out["confusion"])
    assert conf.shape == (10, 10) and (conf.sum(axis=1) == 40).all()
    assert out["accuracy"] == pytest.approx(np.trace(conf) / 400)
    assert main(["explore", "simulate", "--task", "T7", "--runs", "1", "--iterations", "2"]) == 1
    assert "unknown task 'T7'" in capsys.readouterr().err


def test_cli_plots(tmp_path, capsys):
    from acq_console.main import main

    out = tmp_path / "plots"
    assert main(["explore", "simulate", "--task", "T1", "--runs", "1", "--iterations", "12", "--plot", str(out), "--plot-iterations", "0,5,100"]) == 0
    names = sorted(p.name for p in out.iterdir())
    assert "gamma_T1.png" in names and "visits_T1_full.png" in names and "grid_T1_full_run0.png" in names
    assert {"attention_T1_full_run0_k0.png", "attention_T1_full_run0_k5.png", "attention_T1_full_run0_k11.png"} <= set(names)
    assert f"plots -> {out}" in capsys.readouterr().out
