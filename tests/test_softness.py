"""Softness model: features, alignment, press detection, fits, Gaussians, posterior, LOO; bad input."""

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from acq_common.errors import (
    AlignmentError,
    FitError,
    ModelError,
    ModelFileError,
    NoContactError,
    NotEnoughDataError,
    SingularCovarianceError,
)
from acq_models.align_streams import overlap, resample
from acq_models.softness import (
    ContactSeries,
    PressFit,
    PressSegment,
    SoftnessModel,
    contact_features,
    detect_presses,
    fit_power_law,
    fit_press,
    fit_presses,
    leave_one_out,
    ml_gaussian,
    pair_streams,
    read_presses,
    write_presses,
)
from acq_models.stats import gaussian_logpdf
from formats.regions import FingertipPad

AREA = 1 / 6.2


# --- features and pairing ---------------------------------------------------------------
def test_contact_features_by_hand():
    h = np.array([[0, 0, 0, 0], [10, 0, 5, 1], [255, 255, 0, 0]])
    c_p, c_a = contact_features(h, AREA)
    np.testing.assert_allclose(c_p, [0, 16, 510])
    np.testing.assert_allclose(c_a, [0, 3 * AREA, 2 * AREA])
    _, c_a = contact_features(h, AREA, element_threshold=4)
    np.testing.assert_allclose(c_a, [0, 2 * AREA, 2 * AREA])


def test_resample_linear_and_nearest_by_hand():
    ts = np.array([0, 10, 20])
    v = np.array([[0.0], [1.0], [4.0]])
    np.testing.assert_allclose(resample(ts, v, [0, 5, 10, 15, 20]).ravel(), [0, 0.5, 1, 2.5, 4])
    np.testing.assert_allclose(resample(ts, v, [4, 6, 16], method="nearest").ravel(), [0, 1, 4])
    out = resample(ts, v, [-1, 21])
    assert np.all(np.isnan(out))  # never extrapolated
    with pytest.raises(AlignmentError, match="not sorted"):
        resample([10, 0], v[:2], [5])
    with pytest.raises(AlignmentError, match="unknown"):
        resample(ts, v, [5], method="cubic")
    with pytest.raises(AlignmentError, match="do not overlap"):
        overlap([0, 10], [20, 30])


def test_resample_keeps_nanosecond_precision_at_epoch_times():
    base = 1_767_225_600_000_000_000
    ts = base + np.array([0, 33_333_333])
    out = resample(ts, np.array([[0.0], [33_333_333.0]]), [base + 12_345_678])
    assert out[0, 0] == pytest.approx(12_345_678, abs=1e-3)


@settings(max_examples=30, deadline=None)
@given(st.lists(st.integers(0, 10**6), min_size=2, max_size=30, unique=True), st.floats(-5, 5), st.floats(-100, 100))
def test_linear_resampling_is_exact_on_lines(times, slope, intercept):
    ts = np.sort(np.array(times, dtype=np.int64))
    v = slope * ts.astype(float) + intercept
    td = np.linspace(ts[0], ts[-1], 17).astype(np.int64)
    np.testing.assert_allclose(resample(ts, v[:, None], td).ravel(), slope * td + intercept, rtol=1e-9, atol=1e-6)


def _pose(z, x=1.0, y=2.0, station=1):
    pose = np.full((len(z), 8, 7), np.nan, np.float32)
    pose[:, station - 1, 0] = x
    pose[:, station - 1, 1] = y
    pose[:, station - 1, 2] = z
    return pose


def test_pair_streams_interpolates_tracker_onto_tactile_times():
    pad = FingertipPad.load()
    tac_t = np.array([0, 20, 40, 60, 80]) * 1_000_000
    tac = np.zeros((5, 361), np.uint8)
    tac[:, pad.elements.ravel()[:3]] = [[0, 0, 0], [5, 0, 0], [5, 5, 0], [9, 9, 9], [0, 0, 0]]
    trk_t = np.array([10, 43.333, 76.667]).round(3) * 1_000_000
    trk = _pose(np.array([20.0, 20.3, 20.6]))
    series = pair_streams(tac_t, tac, trk_t.astype(np.int64), trk, pad=pad)
    np.testing.assert_array_equal(series.t_ns, [20_000_000, 40_000_000, 60_000_000])  # inside the tracker span
    np.testing.assert_allclose(series.c_P, [5, 10, 27])
    np.testing.assert_allclose(series.c_A, [AREA, 2 * AREA, 3 * AREA])
    np.testing.assert_allclose(series.xyz[:, 2], [20.0 + 0.3 * 10 / 33.333, 20.0 + 0.3 * 30 / 33.333, 20.3 + 0.3 * 16.667 / 33.334], rtol=1e-5)


def test_pair_streams_with_an_inactive_station():
    with pytest.raises(NotEnoughDataError, match="station 2"):
        pair_streams([0, 1], np.zeros((2, 361)), [0, 1], _pose(np.array([1.0, 2.0])), station=2)
    with pytest.raises(ModelError, match="1..8"):
        pair_streams([0, 1], np.zeros((2, 361)), [0, 1], _pose(np.array([1.0, 2.0])), station=9)


# --- press detection ------------------------------------------------------------------------
def test_press_segments_by_hand():
    c = np.array([0, 0, 5, 50, 80, 100, 60, 10, 0, 0, 3, 0, 20, 50, 70, 30, 0, 6, 30, 6, 0])
    segs = detect_presses(c, off_threshold=4, on_threshold=40, min_samples=3)
    # cycle 2..7 (peak 5), the 3 at index 10 is noise, cycle 12..15 (peak 14), 17..19 never reaches 40
    assert segs == [PressSegment(2, 5, 8), PressSegment(12, 14, 16)]
    assert detect_presses(c, off_threshold=4, on_threshold=40, min_samples=4) == [PressSegment(2, 5, 8)]
    with pytest.raises(ModelError, match="below"):
        detect_presses(c, off_threshold=40, on_threshold=4)


# --- fits -----------------------------------------------------------------------------------
def test_power_law_fit_recovers_parameters_and_residual():
    x = np.array([0.0, 1.0, 4.0, 9.0])  # x^1.5 = 0, 1, 8, 27
    r = 0.1 * np.array([7.0, -8.0, 1.0, 0.0])  # orthogonal to (x^1.5, 1): the fit cannot absorb it
    y = 3.0 * x**1.5 + 2.0 + r
    k, b, rss = fit_power_law(x, y)
    assert k == pytest.approx(3.0)
    assert b == pytest.approx(2.0)
    assert rss == pytest.approx(1.14)


def test_power_law_fit_degenerate():
    with pytest.raises(FitError, match="at least 3"):
        fit_power_law([1, 2], [1, 2])
    with pytest.raises(FitError, match="same regressor"):
        fit_power_law([2, 2, 2], [1, 2, 3])


def _series(z, c_p, c_a):
    n = len(z)
    xyz = np.column_stack([np.full(n, 3.0), np.full(n, 4.0), z])
    return ContactSeries(np.arange(n) * 20_000_000, np.asarray(c_p, float), np.asarray(c_a, float), xyz)


def test_fit_press_indentation_sign_and_parameters():
    d = np.array([0.0, 0.1, 0.2, 0.3, 0.4])
    area = np.array([1, 2, 3, 4, 5]) * AREA
    c_p = 1000 * d**1.5 + 20
    series = _series(25.0 + d, c_p, area)  # Liberty frame, +Z down: pressing in increases z
    fit = fit_press(series, PressSegment(0, 4, 5), material="m")
    assert (fit.n1, fit.n2) == (pytest.approx(1000.0), pytest.approx(20.0))
    assert fit.phi_N == pytest.approx(0.0, abs=1e-9)
    assert fit.depth_cm == pytest.approx(0.4)
    assert (fit.x_cm, fit.y_cm, fit.n_samples) == (3.0, 4.0, 5)
    k, b, _ = fit_power_law(area, c_p)
    assert (fit.a1, fit.a2) == (pytest.approx(k), pytest.approx(b))
    up = fit_press(_series(25.0 - d, c_p, area), PressSegment(0, 4, 5), z_sign=-1.0)  # a Z-up frame
    assert up.n1 == pytest.approx(1000.0)


def test_fit_presses_no_contact_and_too_short():
    zeros = _series(np.zeros(10), np.zeros(10), np.zeros(10))
    with pytest.raises(NoContactError):
        fit_presses(zeros)
    short = _series(np.zeros(5), [0, 50, 100, 0, 0], [0, 1, 2, 0, 0])
    with pytest.raises(NotEnoughDataError, match="no press"):
        fit_presses(short)


def test_presses_cut_by_the_recordings_ends_are_left_out_and_said():
    # A run that starts mid-press holds no contact onset: z0 and the area would count from there,
    # and a soft press so cut fits as a hard one (n1 1463, a1 300 against about 1050 and 150: a
    # wrong cell in a loaded object map). One whose peak is the last sample has no full press phase.
    d = np.r_[np.zeros(3), np.linspace(0.1, 0.8, 8), np.linspace(0.7, 0.0, 8), np.zeros(3)]
    c_p = np.where(d > 0, 1000 * d**1.5, 0.0)
    area = np.where(d > 0, np.ceil(10 * d), 0) * AREA
    whole = _series(25.0 + d, c_p, area)
    assert len(fit_presses(whole)) == 1
    cut = ContactSeries(whole.t_ns[6:], whole.c_P[6:], whole.c_A[6:], whole.xyz[6:])  # from mid-press
    two = ContactSeries(np.r_[cut.t_ns, cut.t_ns[-1] + 20_000_000 * (1 + np.arange(len(d) + 11))],
                        np.r_[cut.c_P, c_p, c_p[:11]], np.r_[cut.c_A, area, area[:11]],
                        np.r_[cut.xyz, whole.xyz, whole.xyz[:11]])
    skipped = []
    fits = fit_presses(two, skipped=skipped)  # cut at the start, whole, cut before its peak at the end
    assert len(fits) == 1 and fits[0].t_start_ns == two.t_ns[len(cut) + 3]
    assert fits[0].n1 == pytest.approx(fit_presses(whole)[0].n1)
    assert len(skipped) == 2
    assert "in contact from the recording's first sample" in skipped[0]
    assert "cut before its peak by the recording's end" in skipped[1]


# --- Gaussians, posterior -----------------------------------------------------------------------
def test_ml_gaussian_by_hand():
    mu, cov = ml_gaussian(np.array([[0, 0], [2, 0], [0, 2], [2, 2]]), ridge=0.0)
    np.testing.assert_allclose(mu, [1, 1])
    np.testing.assert_allclose(cov, np.eye(2))  # ML: divide by n
    _, cov = ml_gaussian(np.array([[0, 0], [2, 0], [0, 2], [2, 2]]), ridge=0.5)
    np.testing.assert_allclose(cov, 1.5 * np.eye(2))


def test_ml_gaussian_degenerate():
    with pytest.raises(NotEnoughDataError, match="at least 2"):
        ml_gaussian(np.array([[1.0, 2.0]]))
    with pytest.raises(SingularCovarianceError, match="zero variance"):
        ml_gaussian(np.array([[1.0, 2.0], [1.0, 2.0], [1.0, 2.0]]))
    # collinear presses: singular ML covariance, invertible with the relative ridge
    _, cov = ml_gaussian(np.array([[0.0, 0.0], [1.0, 2.0], [2.0, 4.0]]))
    assert np.linalg.det(cov) > 0
    with pytest.raises(SingularCovarianceError, match="singular"):
        ml_gaussian(np.array([[0.0, 0.0], [1.0, 2.0], [2.0, 4.0]]), ridge=0.0)


def test_gaussian_logpdf_by_hand():
    assert gaussian_logpdf(np.array([[1.0, 1.0]]), np.array([1.0, 1.0]), np.eye(2))[0] == pytest.approx(-np.log(2 * np.pi))
    cov = np.diag([4.0, 1.0])
    val = gaussian_logpdf(np.array([[2.0, 0.0]]), np.zeros(2), cov)[0]
    assert val == pytest.approx(-0.5 * (1.0 + np.log(4.0) + 2 * np.log(2 * np.pi)))


def _press(material, n, a):
    return PressFit(material, n[0], n[1], a[0], a[1], 0.0, 0.0, 10, 0, 0, 0.0, 0.0, 0.1, 100.0)


def _two_materials():
    off = [(-1, -1), (1, -1), (-1, 1), (1, 1)]
    presses = [_press("soft", (10 + dx, 0 + dy), (5 + dx, 1 + dy)) for dx, dy in off]
    presses += [_press("hard", (20 + dx, 0 + dy), (5 + dx, 1 + dy)) for dx, dy in off]
    return presses


def test_material_posterior_by_hand():
    model = SoftnessModel.train(_two_materials(), ridge=0.0)
    assert model.materials == ("hard", "soft")
    np.testing.assert_allclose(model.mu_N, [[20, 0], [10, 0]])
    np.testing.assert_allclose(model.sigma_N[0], np.eye(2))
    # n = (14, 0): squared distances 36 (hard) and 16 (soft); A identical for both
    post = np.exp(model.log_posterior(np.array([[14.0, 0.0]]), np.array([[5.0, 1.0]])))[0]
    ratio = np.exp(-0.5 * 16) / np.exp(-0.5 * 36)
    np.testing.assert_allclose(post, [1 / (1 + ratio), ratio / (1 + ratio)])
    assert model.classify([_press("?", (14, 0), (5, 1))])[0] == ["soft"]


def test_softness_model_degenerate_and_files(tmp_path):
    with pytest.raises(NotEnoughDataError, match="2 presses"):
        SoftnessModel.train([_press("a", (1, 2), (3, 4)), _press("b", (1, 2), (3, 4)), _press("b", (2, 3), (4, 5))])
    with pytest.raises(NotEnoughDataError, match="2 materials"):
        SoftnessModel.train([_press("a", (1, 2), (3, 4)), _press("a", (2, 3), (4, 5))])
    with pytest.raises(SingularCovarianceError):
        SoftnessModel.train([_press("a", (1, 2), (3, 4))] * 3 + [_press("b", (1, 2), (3, 4)), _press("b", (2, 3), (4, 5))])
    model = SoftnessModel.train(_two_materials())
    model.save(tmp_path / "s.json")
    back = SoftnessModel.load(tmp_path / "s.json")
    np.testing.assert_allclose(back.sigma_A, model.sigma_A)
    assert back.presses == (4, 4)
    doc = (tmp_path / "s.json").read_text().replace('"sigma_N": [', '"sigma_N": [[0, 0], [0, 0]], "x": [', 1)
    (tmp_path / "bad.json").write_text(doc)
    with pytest.raises(SingularCovarianceError, match="not positive definite"):
        SoftnessModel.load(tmp_path / "bad.json")


def test_leave_one_out_on_separated_materials():
    materials, true, pred, conf = leave_one_out(_two_materials() + [_press("soft", (10, 0), (5, 1)), _press("hard", (20, 0), (5, 1))])
    assert materials == ("hard", "soft")
    np.testing.assert_array_equal(conf, [[5, 0], [0, 5]])
    with pytest.raises(NotEnoughDataError, match="at least 3"):
        leave_one_out(_two_materials()[:2] + _two_materials()[4:])


def test_presses_table_round_trip_and_garbage(tmp_path):
    presses = _two_materials()
    write_presses(tmp_path / "p.csv", presses)
    head = (tmp_path / "p.csv").read_text().splitlines()[0]
    assert head.startswith("material,n1,n2,a1,a2,phi_N,phi_A")
    assert read_presses(tmp_path / "p.csv") == presses
    (tmp_path / "bad.csv").write_text("material,n1\nsoft,1\n")
    with pytest.raises(ModelFileError, match="needs columns"):
        read_presses(tmp_path / "bad.csv")
    (tmp_path / "bad.csv").write_text("material,n1,n2,a1,a2\nsoft,1,2,3,4\nsoft,1,x,3,4\n")
    with pytest.raises(ModelFileError, match="line 3"):
        read_presses(tmp_path / "bad.csv")
    (tmp_path / "bad.csv").write_text("material,n1,n2,a1,a2\nsoft,1,nan,3,4\n")
    with pytest.raises(ModelFileError, match="non-finite"):
        read_presses(tmp_path / "bad.csv")
    (tmp_path / "bad.csv").write_text("material,n1,n2,a1,a2\n")
    with pytest.raises(NotEnoughDataError, match="no rows"):
        read_presses(tmp_path / "bad.csv")


# --- the simulated scenario is physically consistent ------------------------------------------
def test_scenario_pad_and_tracker_agree():
    from acq_synthetic.scenarios import REFERENCE_MATERIALS, SoftnessScenario

    scenario = SoftnessScenario.calibration(REFERENCE_MATERIALS[1], 3, seed=2, tracker_noise_cm=0.0, element_noise=0.0)
    t = np.arange(0, scenario.duration_s, 0.01)
    pad = FingertipPad.load()
    tac = scenario.block("tekscan/pressure", t)
    pose = scenario.block("polhemus/pose", t)
    assert tac.dtype == np.uint8 and tac.shape == (len(t), 361)
    assert pose.dtype == np.float32 and pose.shape == (len(t), 8, 7)
    assert np.all(np.isnan(pose[:, 1:]))  # only station 1 is active
    others = np.setdiff1d(np.arange(361), pad.elements.ravel())
    assert not tac[:, others].any()  # only the fingertip pad is touched
    c_p, c_a = contact_features(pad.take(tac), pad.element_area_cm2)
    depth = pose[:, 0, 2] - scenario.surface_z  # +Z down: pressing in increases z
    assert np.all(c_p[depth <= 0] == 0)
    deep = depth > 0.05
    assert np.all(c_p[deep] > 0)
    # Hertz-like: c_P = k d^1.5, within quantisation of the uint8 elements
    press = scenario.presses[0]
    i = (t > press.t_start) & (t < press.t_start + press.duration_s) & deep
    np.testing.assert_allclose(c_p[i], press.stiffness * depth[i] ** 1.5, atol=0.5 * 16 + 1, rtol=0.01)
    # the contact area grows with depth
    order = np.argsort(depth[i])
    assert np.all(np.diff(c_a[i][order]) >= -1e-12)
    with pytest.raises(ValueError):
        SoftnessScenario([], [])


@settings(max_examples=60, deadline=None)
@given(st.lists(st.tuples(st.integers(4, 20), st.integers(1, 20), st.floats(41, 4000), st.integers(1, 10)), min_size=1, max_size=8))
def test_press_detection_finds_every_constructed_press(cycles):
    off, on = 4.0, 40.0
    c, expected = [0.0], []
    for rise, fall, peak, gap in cycles:
        start = len(c)
        c += list(off + 0.5 + (peak - off - 0.5) * np.arange(1, rise + 1) / rise)  # strictly rising, all > off
        c += list(off + 0.5 + (peak - off - 0.5) * (1 - np.arange(1, fall + 1) / (fall + 1)))  # falling, > off
        expected.append(PressSegment(start, start + rise - 1, start + rise + fall))
        c += [0.0] * gap
    assert detect_presses(np.array(c), off_threshold=off, on_threshold=on, min_samples=4) == expected
