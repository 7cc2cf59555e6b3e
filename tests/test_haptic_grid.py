"""Haptic grid: geometry, recursive update, entropy, extrapolation — hand-computed values."""

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from acq_common.errors import ModelError
from acq_models.haptic_grid import H_FLOOR, HapticGrid, extrapolate, map_index
from acq_models.stats import entropy_bits


def test_grid_geometry_and_cells():
    grid = HapticGrid.create(("a", "b"), (0.2, 2.9), (-1.0, 0.5), cell_cm=1.0)
    assert (grid.x0, grid.y0, grid.shape) == (0.0, -1.0, (2, 3))
    iy, ix = grid.cell_of([0.0, 2.99, 1.5], [-1.0, 0.99, 0.0])
    np.testing.assert_array_equal(iy, [0, 1, 1])
    np.testing.assert_array_equal(ix, [0, 2, 1])
    with pytest.raises(ModelError, match="outside the grid"):
        grid.cell_of([3.0], [0.0])
    xc, yc = grid.cell_centres()
    np.testing.assert_allclose(xc, [0.5, 1.5, 2.5])
    np.testing.assert_allclose(yc, [-0.5, 0.5])
    with pytest.raises(ModelError):
        HapticGrid.create(("a",), (0, 1), (0, 1))
    with pytest.raises(ModelError):
        HapticGrid.create(("a", "b"), (0, 1), (0, 1), cell_cm=0)


def test_cells_start_uniform():
    grid = HapticGrid.create(("a", "b", "c"), (0, 1.5), (0, 0.5))
    np.testing.assert_allclose(grid.posterior, 1 / 3)
    np.testing.assert_allclose(grid.entropy(), np.log2(3))
    assert np.all(grid.map_index() == -1)


def test_recursive_update_by_hand():
    grid = HapticGrid.create(("a", "b"), (0, 1.5), (0, 0.5))
    grid.update([0.5], [0.5], np.log([[0.8, 0.2]]))
    np.testing.assert_allclose(grid.posterior[0, 0], [0.8, 0.2])
    grid.update([0.3], [0.1], np.log([[0.9, 0.1]]))  # same cell: ∝ 0.72, 0.02
    np.testing.assert_allclose(grid.posterior[0, 0], [0.72 / 0.74, 0.02 / 0.74])
    np.testing.assert_allclose(grid.posterior[0, 1], [0.5, 0.5])  # the other cell is untouched
    assert grid.presses.tolist() == [[2, 0]]
    assert grid.map_index().tolist() == [[0, -1]]


def test_update_rejects_bad_likelihoods():
    grid = HapticGrid.create(("a", "b"), (0, 1), (0, 1))
    with pytest.raises(ModelError, match="not finite"):
        grid.update([0.5], [0.5], [[0.0, -np.inf]])
    with pytest.raises(ModelError, match="3 materials"):
        grid.update([0.5], [0.5], [[0.0, 0.0, 0.0]])


@settings(max_examples=30, deadline=None)
@given(st.integers(0, 2**31 - 1), st.integers(1, 25))
def test_batch_update_equals_one_by_one(seed, n):
    rng = np.random.default_rng(seed)
    x, y = rng.uniform(0, 3, n), rng.uniform(0, 2, n)
    ll = rng.normal(0, 20, size=(n, 3))
    one = HapticGrid.create(("a", "b", "c"), (0, 2.9), (0, 1.9))
    batch = HapticGrid.create(("a", "b", "c"), (0, 2.9), (0, 1.9))
    for k in range(n):
        one.update(x[k : k + 1], y[k : k + 1], ll[k : k + 1])
    batch.update(x, y, ll)
    np.testing.assert_allclose(batch.posterior, one.posterior, atol=1e-12)
    np.testing.assert_allclose(batch.posterior.sum(axis=-1), 1.0)


def test_entropy_by_hand():
    np.testing.assert_allclose(entropy_bits(np.array([[0.5, 0.5], [1.0, 0.0]])), [1.0, 0.0])
    assert entropy_bits(np.array([0.5, 0.25, 0.25])) == pytest.approx(1.5)


def test_extrapolation_by_hand():
    p = np.full((3, 3, 2), 0.5)
    explored = np.zeros((3, 3), bool)
    p[0, 0] = [0.9, 0.1]
    p[0, 1] = [1.0, 0.0]
    explored[0, 0] = explored[0, 1] = True
    out = extrapolate(p, explored)
    h00 = -(0.9 * np.log2(0.9) + 0.1 * np.log2(0.1))
    w = {"00": 1 / h00, "01": 1 / H_FLOOR, "uniform": 1.0}
    # centre: neighbours (0,0), (0,1) and six uniform cells
    num = w["00"] * np.array([0.9, 0.1]) + w["01"] * np.array([1.0, 0.0]) + 6 * w["uniform"] * np.array([0.5, 0.5])
    np.testing.assert_allclose(out[1, 1], num / (w["00"] + w["01"] + 6))
    # corner (2,2): only uniform neighbours -> stays uniform
    np.testing.assert_allclose(out[2, 2], [0.5, 0.5])
    # explored cells are kept
    np.testing.assert_allclose(out[0, 0], [0.9, 0.1])
    assert entropy_bits(out).mean() < entropy_bits(p).mean()
    assert map_index(out)[2, 2] == -1 and map_index(out)[1, 1] == 0


def test_extrapolation_guard_and_lone_cell():
    p = np.full((1, 1, 2), 0.5)
    np.testing.assert_allclose(extrapolate(p, np.zeros((1, 1), bool)), p)  # no neighbours: unchanged
    with pytest.raises(ModelError, match="h_floor"):
        extrapolate(p, np.zeros((1, 1), bool), h_floor=0)


def test_grid_around_points():
    grid = HapticGrid.around(("a", "b"), np.array([0.5, 3.2]), np.array([1.0, 1.4]), cell_cm=1.0, margin_cells=1)
    assert (grid.x0, grid.y0) == (-1.0, 0.0)
    assert grid.shape == (3, 6)
    with pytest.raises(ModelError):
        HapticGrid.around(("a", "b"), np.array([]), np.array([]))


@settings(max_examples=40, deadline=None)
@given(st.integers(0, 2**31 - 1), st.integers(1, 6), st.integers(1, 6), st.integers(2, 4))
def test_extrapolation_properties(seed, ny, nx, m):
    rng = np.random.default_rng(seed)
    p = rng.dirichlet(np.ones(m) * 0.3, size=(ny, nx))
    explored = rng.random((ny, nx)) < 0.4
    p[~explored] = 1.0 / m  # unexplored cells are uniform
    out = extrapolate(p, explored)
    np.testing.assert_allclose(out.sum(axis=-1), 1.0)
    np.testing.assert_array_equal(out[explored], p[explored])
    h_in, h_out = entropy_bits(p), entropy_bits(out)
    assert np.all(h_out[~explored] <= h_in[~explored] + 1e-9)  # uniform cells can only become more certain
