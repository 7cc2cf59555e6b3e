"""End to end: simulated experiments recorded through real XML/MCAP files, read back
with importers.load, and run through the ``handle grasp`` / ``handle softness`` commands."""

import json

import numpy as np
import pytest

from acq_console.main import main
from acq_models.grasp import GraspModel
from acq_models.softness import SoftnessModel, read_presses
from acq_synthetic.scenarios import (
    REFERENCE_MATERIALS,
    GraspScenario,
    SoftnessScenario,
    record_grasp,
    record_softness_run,
    task_segments,
)
from formats.regions import PRIMITIVES

START_NS = 1_767_225_600_000_000_000


def run(capsys, *argv):
    capsys.readouterr()
    rc = main([str(a) for a in argv])
    out = capsys.readouterr()
    return rc, out.out, out.err


# --- softness ---------------------------------------------------------------------------
@pytest.fixture(scope="module")
def calibration_runs(tmp_path_factory):
    """Ten presses on each reference material, one run folder each (tactile 50 Hz, tracker 30 Hz)."""
    root = tmp_path_factory.mktemp("softness")
    runs = {}
    for k, material in enumerate(REFERENCE_MATERIALS):
        fmt = "xml" if k == 0 else "mcap"
        run_dir = root / material.name / "run-001"
        record_softness_run(run_dir, SoftnessScenario.calibration(material, 10, seed=k), fmt=fmt, start_ns=START_NS + k * 10**11)
        runs[material.name] = run_dir
    return root, runs


@pytest.fixture(scope="module")
def calibration_tables(calibration_runs):
    """``handle softness fit`` of every calibration run: material -> presses table."""
    root, runs = calibration_runs
    tables = {}
    for name, run_dir in runs.items():
        out = root / f"{name}.csv"
        assert main(["softness", "fit", str(run_dir), "--material", name, "--out", str(out)]) == 0
        tables[name] = out
    return tables


def test_three_materials_fit_train_leave_one_out(calibration_runs, calibration_tables, capsys):
    root, _ = calibration_runs
    for name, out in calibration_tables.items():
        presses = read_presses(out)
        assert 8 <= len(presses) <= 10  # ten presses recorded; an edge case may be too short to fit
        assert {p.material for p in presses} == {name}
        assert all(p.phi_N >= 0 and p.phi_A >= 0 and p.n_samples >= 4 for p in presses)
    tables = list(calibration_tables.values())
    rc, _, err = run(capsys, "softness", "train", "--params", *tables, "--out", root / "softness.json")
    assert rc == 0, err
    model = SoftnessModel.load(root / "softness.json")
    n1 = dict(zip(model.materials, model.mu_N[:, 0]))
    assert n1["soft"] < n1["medium"] < n1["hard"]  # kinesthetic stiffness follows hardness
    rc, text, err = run(capsys, "softness", "loo", "--params", *tables, "--json", "--plot", root / "loo.png")
    assert rc == 0, err
    result = json.loads(text)  # stdout is the JSON alone; the success line goes to stderr
    n = sum(len(read_presses(t)) for t in tables)
    assert err == f"wrote {root / 'loo.png'}: leave-one-out confusion table of {n} presses\n"
    conf = np.array(result["confusion"])
    with capsys.disabled():
        print(f"\nsoftness leave-one-out accuracy {result['accuracy']:.3f} (rows true {result['materials']})\n{conf}")
    assert conf.sum() == sum(len(read_presses(t)) for t in tables)
    assert result["accuracy"] >= 0.9
    assert (root / "loo.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"


def test_fit_from_the_two_files_on_the_coordinator_clock(calibration_runs, capsys):
    root, runs = calibration_runs
    run_dir = runs["medium"]
    out = root / "files.csv"
    rc, _, err = run(capsys, "softness", "fit", run_dir / "tekscan.mcap", run_dir / "polhemus.mcap", "--material", "medium", "--clock", "coordinator", "--out", out)
    assert rc == 0, err
    assert len(read_presses(out)) >= 8


def _object_truth(x, y):
    return int(x >= 4.0)  # left part soft, right part hard


def test_two_material_object_map(calibration_tables, tmp_path, capsys):
    tables = [calibration_tables[m] for m in ("soft", "hard")]
    rng = np.random.default_rng(3)
    positions = [(x + 0.5 + rng.uniform(-0.2, 0.2), y + 0.5 + rng.uniform(-0.2, 0.2)) for x in range(8) for y in range(5) if (x + 2 * y) % 3 == 0]
    scenario = SoftnessScenario.two_material_object((REFERENCE_MATERIALS[0], REFERENCE_MATERIALS[2]), positions, _object_truth, seed=11)
    record_softness_run(tmp_path / "object" / "run-001", scenario, fmt="mcap", start_ns=START_NS)
    rc, _, err = run(capsys, "softness", "train", "--params", *tables, "--out", tmp_path / "m.json")
    assert rc == 0, err
    out = tmp_path / "map"
    rc, text, err = run(capsys, "softness", "map", "--model", tmp_path / "m.json", tmp_path / "object" / "run-001", "--cell-cm", 1, "--extent", 0, 7.99, 0, 4.99, "--out", out)
    assert rc == 0, err
    summary = json.loads((out / "grid.json").read_text())
    materials = summary["materials"]
    presses = np.load(out / "presses.npy")
    mapped = np.load(out / "map.npy")
    assert presses.shape == mapped.shape == (5, 8)
    xs = summary["x0_cm"] + (np.arange(8) + 0.5)
    ys = summary["y0_cm"] + (np.arange(5) + 0.5)
    truth_names = np.array([[("soft", "hard")[_object_truth(x, y)] for x in xs] for y in ys])
    explored = presses > 0
    assert explored.sum() >= 10
    got = np.array(materials)[mapped[explored]]
    np.testing.assert_array_equal(got, truth_names[explored])
    assert np.all(mapped[~explored] == -1)
    h0, h1 = np.load(out / "entropy.npy"), np.load(out / "entropy_extrapolated.npy")
    assert h1.mean() < h0.mean()
    assert summary["mean_entropy_extrapolated_bits"] == pytest.approx(h1.mean())
    post = np.load(out / "posterior_extrapolated.npy")
    np.testing.assert_allclose(post.sum(axis=-1), 1.0)
    np.testing.assert_allclose(post[explored], np.load(out / "posterior.npy")[explored])
    assert (out / "maps.png").read_bytes()[:4] == b"\x89PNG"
    with capsys.disabled():
        print(f"\nhaptic map: {explored.sum()} explored cells of {explored.size}, mean entropy {h0.mean():.3f} -> {h1.mean():.3f} bits")


def test_softness_degenerate_runs(tmp_path, capsys):
    # a run where the finger hovers and never touches: pressing depth below the surface is never reached
    scenario = SoftnessScenario.calibration(REFERENCE_MATERIALS[1], 2, seed=5, surface_z=25.0, hover_cm=0.5)
    scenario.presses = [p.__class__(**{**p.__dict__, "peak_force": 1e-9}) for p in scenario.presses]
    record_softness_run(tmp_path / "run-001", scenario, fmt="mcap")
    rc, _, err = run(capsys, "softness", "fit", tmp_path / "run-001", "--material", "x", "--out", tmp_path / "p.csv")
    assert rc == 1 and "no contact" in err
    (tmp_path / "run-001" / "polhemus.mcap").unlink()
    rc, _, err = run(capsys, "softness", "fit", tmp_path / "run-001", "--material", "x", "--out", tmp_path / "p.csv")
    assert rc == 1 and "polhemus/pose" in err
    one = tmp_path / "one.csv"
    one.write_text("material,n1,n2,a1,a2\nsoft,1,2,3,4\nhard,5,6,7,8\nhard,5.5,6.5,7.5,8.5\n")
    rc, _, err = run(capsys, "softness", "train", "--params", one, "--out", tmp_path / "m.json")
    assert rc == 1 and "at least 2 presses" in err


# --- grasp --------------------------------------------------------------------------------
@pytest.fixture(scope="module")
def grasp_model(tmp_path_factory):
    """Three 3-s demonstrations of each primitive at 500 Hz -> windows -> trained model."""
    root = tmp_path_factory.mktemp("grasp")
    tables = []
    for i, prim in enumerate(PRIMITIVES):
        for k in range(3):
            fmt = "xml" if (i, k) == (0, 0) else "mcap"
            path = root / f"{prim}-{k}.{fmt}"
            record_grasp(path, GraspScenario.demonstration(prim, 3.0, seed=100 * i + k), start_ns=START_NS + k * 10**10)
            table = root / f"{prim}-{k}.csv"
            assert main(["grasp", "windows", str(path), "--label", prim, "--out", str(table)]) == 0
            tables.append(table)
    model = root / "grasp.json"
    assert main(["grasp", "train", "--table", *map(str, tables), "--out", str(model)]) == 0
    return root, model


def _window_truth(scenario, t_ns, start_ns):
    return scenario.labels_at((np.asarray(t_ns) - start_ns) / 1e9 + 0.25)  # label at the window centre


def test_held_out_sequence_recognition(grasp_model, capsys):
    root, model = grasp_model
    order = list(np.random.default_rng(42).permutation(PRIMITIVES)) * 2
    scenario = GraspScenario([(p, 2.0) for p in order], seed=4242)
    path = record_grasp(root / "sequence.mcap", scenario, start_ns=START_NS)
    rc, text, err = run(capsys, "grasp", "infer", "--model", model, path, "--json", "--plot", root / "sequence.png")
    assert rc == 0, err
    result = json.loads(text)
    windows = result["windows"]
    assert len(windows) == int(scenario.duration_s / 0.5)
    assert err == f"wrote {root / 'sequence.png'}: primitive sequence of {len(windows)} windows\n"
    rc, text, err = run(capsys, "grasp", "infer", "--model", model, path, "--out", root / "post.csv",
                        "--plot", root / "sequence2.png")
    assert rc == 0 and err == ""
    assert text == (f"wrote {root / 'sequence2.png'}: primitive sequence of {len(windows)} windows\n"
                    f"wrote {root / 'post.csv'}: posterior and MAP primitive of {len(windows)} windows (CSV)\n")
    assert (root / "post.csv").read_text().startswith("t_ns,map,p_Primitive_1")
    truth = _window_truth(scenario, [w["t_ns"] for w in windows], START_NS)
    pred = [w["map"] for w in windows]
    for w in windows:
        assert sum(w["posterior"].values()) == pytest.approx(1.0, abs=1e-5)
    from acq_models.stats import confusion, format_confusion

    conf = confusion(truth, pred, PRIMITIVES)
    accuracy = np.trace(conf) / conf.sum()
    with capsys.disabled():
        print("\ngrasp held-out sequence\n" + format_confusion(conf, PRIMITIVES))
    assert accuracy >= 0.8
    assert np.all(np.diag(conf) > 0)  # every primitive recognised at least once
    assert (root / "sequence.png").read_bytes()[:4] == b"\x89PNG"
    # the same through a labelled table and 'grasp eval'
    table = root / "sequence.csv"
    assert main(["grasp", "windows", str(path), "--out", str(table)]) == 0
    rc, text, err = run(capsys, "grasp", "eval", "--model", model, "--table", table)
    assert rc == 1 and "labelled" in err
    from acq_models.grasp import WindowTable

    labelled = WindowTable.from_csv(table)
    labelled.labels = _window_truth(scenario, labelled.t_ns, START_NS)
    labelled.to_csv(table)
    rc, text, err = run(capsys, "grasp", "eval", "--model", model, "--table", table, "--json", "--plot", root / "confusion.png")
    assert rc == 0, err
    assert json.loads(text)["confusion"] == conf.tolist()
    assert err == f"wrote {root / 'confusion.png'}: confusion table of {int(conf.sum())} windows\n"
    assert (root / "confusion.png").read_bytes()[:4] == b"\x89PNG"


def test_two_tasks_told_apart(grasp_model, capsys):
    root, model = grasp_model
    demos, held_out = [], {}
    for task in ("reorientation", "displacement"):
        for k in range(4):
            scenario = GraspScenario(task_segments(task, 4, seed=10 * k), seed=500 + k)
            path = record_grasp(root / f"{task}-{k}.mcap", scenario, start_ns=START_NS)
            if k < 3:
                demos += ["--demo", f"{task}={path}"]
            else:
                held_out[task] = path
    rc, _, err = run(capsys, "grasp", "tasks", "train", "--model", model, *demos, "--out", root / "tasks.json")
    assert rc == 0, err
    rc, text, err = run(capsys, "grasp", "tasks", "classify", "--model", model, "--tasks", root / "tasks.json", *held_out.values(), "--json")
    assert rc == 0, err
    result = json.loads(text)
    assert [r["task"] for r in result] == list(held_out)
    for r in result:
        assert r["posterior"][r["task"]] > 0.9


def test_grasp_model_on_a_recording_without_tactile_data(grasp_model, tmp_path, capsys):
    _, model = grasp_model
    scenario = SoftnessScenario.calibration(REFERENCE_MATERIALS[0], 1, seed=1)
    record_softness_run(tmp_path / "run", scenario, fmt="mcap")
    rc, _, err = run(capsys, "grasp", "infer", "--model", model, tmp_path / "run" / "polhemus.mcap")
    assert rc == 1 and "no tekscan/pressure" in err
    rc, _, err = run(capsys, "grasp", "train", "--table", tmp_path / "missing.csv", "--out", tmp_path / "g.json")
    assert rc == 1 and "cannot read" in err
    assert GraspModel.load(model).classes == PRIMITIVES


def test_grasp_scenario_through_the_tekscan_simulator_and_driver(grasp_model, tmp_path):
    """The scenario is a signal source: the bridge simulator serves it over a pty to the
    real driver; the frames are written like a client's file and recognised."""
    import time

    import formats
    import importers
    from acq_clients.devices.tekscan import TekscanGrip
    from formats.frames import FrameBlock
    from formats.meta import Header
    from replay.sim_tekscan import TekscanBridgeSimulator

    _, model = grasp_model
    scenario = GraspScenario([("Primitive_3", 2.0), ("Primitive_7", 2.0)], seed=77)
    sim = TekscanBridgeSimulator.open(rate_hz=500.0, source=scenario).start()
    dev = TekscanGrip(rate_hz=500.0, **sim.driver_config)
    frames = []
    try:
        dev.open()
        dev.start()
        deadline = time.monotonic() + 20.0
        while len(frames) < 2000 and time.monotonic() < deadline:
            frames += dev.read(0.1)
        dev.stop()
    finally:
        dev.close()
        sim.stop()
    assert len(frames) >= 2000
    frames = frames[:2000]
    path = tmp_path / "tekscan.mcap"
    with formats.open_writer(path, Header(device="tekscan", streams=["tekscan/pressure"])) as writer:
        writer.write_block(FrameBlock.from_frames("tekscan/pressure", frames))
    rec = importers.load(path)
    assert [f.seq for f in frames] == rec.streams["tekscan/pressure"].seq.tolist()
    from acq_models.grasp import windows_from_recording

    table = windows_from_recording(rec)
    _, pred = GraspModel.load(model).infer(table)
    # frame k is the scenario at k / 500 s; windows start at the first frame's wall-clock time
    t0 = rec.streams["tekscan/pressure"].t_ns[0]
    truth = scenario.labels_at((table.t_ns - t0) / 1e9 + 0.25)
    agree = np.mean(np.array(pred) == np.array(truth))
    assert agree >= 0.75, list(zip(truth, pred))


def test_a_recording_cut_by_a_crash(grasp_model, tmp_path, capsys):
    """Strict loading refuses a cut file with the file's name; --no-strict models every intact sample."""
    _, model = grasp_model
    path = tmp_path / "long.mcap"
    record_grasp(path, GraspScenario.demonstration("Primitive_3", 15.0, seed=8))
    data = path.read_bytes()
    cut = tmp_path / "cut.mcap"
    cut.write_bytes(data[: int(len(data) * 0.6)])
    rc, _, err = run(capsys, "grasp", "windows", cut, "--out", tmp_path / "w.csv")
    assert rc == 1 and "cut.mcap" in err
    rc, _, err = run(capsys, "grasp", "windows", cut, "--no-strict", "--out", tmp_path / "w.csv")
    assert rc == 0, err
    assert "cut.mcap" in err  # the problem is reported
    from acq_models.grasp import WindowTable

    table = WindowTable.from_csv(tmp_path / "w.csv")
    assert 0 < len(table) < 30
    rc, text, err = run(capsys, "grasp", "infer", "--model", model, "--table", tmp_path / "w.csv", "--json")
    assert {w["map"] for w in json.loads(text)["windows"]} == {"Primitive_3"}


def test_a_skewed_tracker_clock_needs_the_coordinator_timebase(calibration_runs, tmp_path, capsys):
    """The tracker client's clock runs 300 ms ahead; its offset probes say so.
    Pairing on the raw client clocks mismatches depth and pressure; on the
    coordinator timebase the fits equal those of an unskewed recording."""
    material = REFERENCE_MATERIALS[1]
    fits = {}
    for name, skew in (("ok", 0), ("skewed", 300_000_000)):
        run_dir = tmp_path / name / "run-001"
        record_softness_run(run_dir, SoftnessScenario.calibration(material, 6, seed=21), fmt="mcap", tracker_clock_skew_ns=skew)
        for clock in ("client", "coordinator"):
            out = tmp_path / f"{name}-{clock}.csv"
            rc, _, err = run(capsys, "softness", "fit", run_dir, "--material", "m", "--clock", clock, "--out", out)
            assert rc == 0, err
            fits[name, clock] = np.array([p.n1 for p in read_presses(out)])
    reference = fits["ok", "coordinator"]
    np.testing.assert_allclose(fits["skewed", "coordinator"], reference, rtol=0.02)
    skewed = fits["skewed", "client"]
    assert len(skewed) != len(reference) or np.max(np.abs(skewed / reference - 1)) > 0.2
