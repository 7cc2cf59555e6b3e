"""``handle grasp ...`` and ``handle softness ...``: the models on recordings.

Handlers import numpy and the models inside themselves so that
``handle --help`` stays fast.
"""

from __future__ import annotations

import argparse
import json
import os
import sys

from acq_common.cli import strict_flag


# --- shared ----------------------------------------------------------------------
def _weights(text: str | None) -> dict[str, float] | None:
    """``"P1=2,Primitive_7=0.5"`` -> {name: weight}."""
    if not text:
        return None
    from acq_common.errors import ModelError

    out = {}
    for part in text.split(","):
        name, sep, val = part.partition("=")
        try:
            out[name.strip()] = float(val)
        except ValueError:
            sep = ""
        if not sep:
            raise ModelError(f"prior entries must be NAME=WEIGHT, got {part!r}")
    return out


def _emit(text: str, out: str | None) -> None:
    if out:
        with open(out, "w", encoding="utf-8") as f:
            f.write(text)
    else:
        sys.stdout.write(text)


def _window_options(args) -> dict:
    from formats.regions import RegionTable

    return {"regions": RegionTable.load(args.regions), "window_ms": args.window_ms, "min_fill": args.min_fill, "strict": args.strict,
            "allow_incomplete": args.allow_incomplete}


def _add_window_args(p: argparse.ArgumentParser) -> None:
    p.add_argument("--window-ms", type=float, default=500.0, help="window length in ms (default 500)")
    p.add_argument("--regions", help="element -> region table (JSON; default: the shipped 15-region table)")
    p.add_argument("--min-fill", type=float, default=0.5, help="drop windows with fewer samples than this x the median (default 0.5)")
    strict_flag(p)
    _add_allow_incomplete(p)


def _wrote(text: str, data_on_stdout: bool) -> None:
    """A success line; on stderr when stdout carries the command's data (a table, JSON)."""
    print(text, file=sys.stderr if data_on_stdout else sys.stdout)


def _add_allow_incomplete(p: argparse.ArgumentParser) -> None:
    p.add_argument("--allow-incomplete", action="store_true",
                   help="use a recording that does not hold its whole run (gaps, drops, device outages, not closed "
                        "cleanly, or judged incomplete by the coordinator); by default it is refused")


# --- grasp -----------------------------------------------------------------------
def _grasp_windows(args) -> int:
    from .inputs import windows_of

    if args.labels_from is not None:
        return _grasp_annotated_windows(args)
    table = windows_of(args.recording, **_window_options(args))
    if args.label is not None:
        from .grasp import normalise_label

        table.labels = [normalise_label(args.label)] * len(table)
    table.to_csv(args.out)
    print(f"wrote {args.out}: {len(table)} windows of {args.window_ms:g} ms")
    return 0


def _grasp_annotated_windows(args) -> int:
    from acq_common.errors import ModelError

    from .grasp_labels import annotated_windows
    from .inputs import load_recording

    if args.label is not None:
        raise ModelError("give --label (every window) or --labels-from ANNOTATOR (the run's labels), not both")
    options = _window_options(args)
    rec = load_recording(args.recording, strict=options.pop("strict"), allow_incomplete=options.pop("allow_incomplete"))
    found = annotated_windows(rec, args.labels_from, **options)
    found.table.to_csv(args.out)
    print(f"wrote {args.out}: {len(found.table)} windows of {args.window_ms:g} ms labelled by {found.annotator} "
          f"({found.unlabelled} windows outside a grasp-primitive label left out"
          + (f"; {found.other_labels} labels that are not grasp primitives not used" if found.other_labels else "")
          + "; windows on the coordinator clock)")
    return 0


def _grasp_train(args) -> int:
    from acq_common.errors import ModelError

    from .grasp import GraspModel, WindowTable

    table = WindowTable.concat([WindowTable.from_csv(p) for p in args.table])
    if table.labels is None:
        raise ModelError("training tables need a label column (make them with 'handle grasp windows --label L')")
    window_ms = float(args.window_ms) if args.window_ms else 500.0
    model = GraspModel.train(table.levels(), table.labels, alpha=args.alpha, prior=_weights(args.prior), window_ms=window_ms)
    model.save(args.out)
    per = {c: int(model.counts[i, 0].sum()) for i, c in enumerate(model.classes)}
    print(f"grasp model: {len(table)} windows, classes {per}, alpha {args.alpha:g} -> {args.out}")
    return 0


def _infer_table(args):
    from acq_common.errors import ModelError
    from formats.regions import RegionTable

    from .grasp import GraspModel
    from .inputs import windows_of

    model = GraspModel.load(args.model)
    if bool(args.table) == bool(args.recording):
        raise ModelError("give either --table TABLE.csv or a RECORDING")
    if args.table:
        return model, windows_of(args.table)
    return model, windows_of(args.recording, regions=RegionTable.load(args.regions), window_ms=model.window_ms, strict=args.strict,
                             allow_incomplete=args.allow_incomplete)


def _grasp_infer(args) -> int:
    import numpy as np

    model, table = _infer_table(args)
    post, pred = model.infer(table)
    if args.plot:
        from .plots import plot_primitive_sequence

        plot_primitive_sequence(table.t_ns, post, model.classes, args.plot, truth=table.labels)
        _wrote(f"wrote {args.plot}: primitive sequence of {len(table)} windows", not args.out)
    if args.json:
        rows = [
            {"t_ns": int(t), "map": p, "posterior": dict(zip(model.classes, np.round(q, 6).tolist()))}
            for t, p, q in zip(table.t_ns, pred, post)
        ]
        _emit(json.dumps({"classes": list(model.classes), "windows": rows}, indent=1) + "\n", args.out)
    else:
        lines = [",".join(["t_ns", "map", *(f"p_{c}" for c in model.classes)])]
        lines += [",".join([str(int(t)), p, *(f"{v:.6f}" for v in q)]) for t, p, q in zip(table.t_ns, pred, post)]
        _emit("\n".join(lines) + "\n", args.out)
    if args.out:
        _wrote(f"wrote {args.out}: posterior and MAP primitive of {len(table)} windows "
               f"({'JSON' if args.json else 'CSV'})", False)
    return 0


def _grasp_eval(args) -> int:
    from acq_common.errors import ModelError

    from .stats import confusion, format_confusion

    model, table = _infer_table(args)
    if table.labels is None:
        raise ModelError("evaluation needs a labelled table (label column)")
    _, pred = model.infer(table)
    labels = list(model.classes) + sorted(set(table.labels) - set(model.classes))
    conf = confusion(table.labels, pred, labels)
    if args.plot:
        from .plots import plot_confusion

        plot_confusion(conf, [c.replace("Primitive_", "P") for c in labels], args.plot, title="grasp primitives")
        _wrote(f"wrote {args.plot}: confusion table of {int(conf.sum())} windows", True)
    if args.json:
        print(json.dumps({"labels": labels, "rows": "true", "confusion": conf.tolist(), "accuracy": float(conf.trace() / max(conf.sum(), 1))}))
    else:
        print(format_confusion(conf, labels))
    return 0


def _demo_sequence(model, path: str, args) -> list[str]:
    from formats.regions import RegionTable

    from .inputs import windows_of

    table = windows_of(path, regions=RegionTable.load(args.regions), window_ms=model.window_ms, strict=args.strict,
                             allow_incomplete=args.allow_incomplete)
    if args.use_labels:
        from acq_common.errors import ModelError

        if table.labels is None:
            raise ModelError(f"{path}: --use-labels needs a labelled table")
        return table.labels
    return model.infer(table)[1]


def _tasks_train(args) -> int:
    from acq_common.errors import ModelError

    from .grasp import GraspModel
    from .tasks import TaskModel

    model = GraspModel.load(args.model)
    demos: dict[str, list[list[str]]] = {}
    for item in args.demo:
        task, sep, path = item.partition("=")
        if not sep or not task or not path:
            raise ModelError(f"--demo takes TASK=PATH, got {item!r}")
        demos.setdefault(task, []).append(_demo_sequence(model, path, args))
    tasks = TaskModel.train(demos, states=model.classes, alpha=args.alpha, collapse=args.collapse)
    tasks.save(args.out)
    print(f"task model: {', '.join(f'{t} ({len(d)} demos)' for t, d in demos.items())} -> {args.out}")
    return 0


def _tasks_classify(args) -> int:
    from .grasp import GraspModel
    from .tasks import TaskModel

    model = GraspModel.load(args.model)
    tasks = TaskModel.load(args.tasks)
    out = []
    for path in args.demos:
        seq = _demo_sequence(model, path, args)
        best, post = tasks.classify(seq)
        out.append({"path": path, "task": best, "posterior": dict(zip(tasks.tasks, post.tolist())), "windows": len(seq)})
    if args.json:
        print(json.dumps(out, indent=1))
    else:
        for r in out:
            probs = ", ".join(f"{t} {p:.4f}" for t, p in r["posterior"].items())
            print(f"{r['path']}: {r['task']}  ({probs})")
    return 0


# --- softness --------------------------------------------------------------------
def _add_pairing_args(p: argparse.ArgumentParser) -> None:
    p.add_argument("inputs", nargs="+", metavar="RUN_OR_FILES", help="run folder(s), or the tactile and tracker recording files")
    p.add_argument("--station", type=int, default=1, help="tracker station on the fingertip (1-based, default 1)")
    p.add_argument("--z-sign", type=float, default=1.0, choices=(1.0, -1.0), help="+1 when pressing in increases z (Liberty default frame, +Z down), -1 for a Z-up frame")
    p.add_argument("--pad", help="fingertip pad table (JSON; default: the shipped 4 x 4 index pad)")
    p.add_argument("--clock", default="client", choices=("client", "coordinator"), help="pair on the clients' clocks, or on the coordinator timebase from the clock records")
    p.add_argument("--element-threshold", type=float, default=0.0, help="an element is in contact when h > this (default 0)")
    p.add_argument("--off", type=float, default=4.0, help="c_P above this is contact (default 4)")
    p.add_argument("--on", type=float, default=40.0, help="a contact counts as a press when c_P reaches this (default 40)")
    p.add_argument("--min-samples", type=int, default=4, help="fewest samples in a press phase (default 4)")
    strict_flag(p)
    _add_allow_incomplete(p)


def _presses_of(args, material: str = ""):
    from formats.regions import FingertipPad

    from .inputs import softness_inputs
    from .softness import fit_presses, pair_recordings

    pad = FingertipPad.load(args.pad)
    out: list = []
    for tac, trk in softness_inputs(args.inputs, clock=args.clock, strict=args.strict,
                                    allow_incomplete=args.allow_incomplete):
        series = pair_recordings(tac, trk, pad=pad, station=args.station, element_threshold=args.element_threshold)
        skipped: list[str] = []
        out += fit_presses(series, material=material, z_sign=args.z_sign, off_threshold=args.off, on_threshold=args.on,
                           min_samples=args.min_samples, skipped=skipped)
        for note in skipped:
            print(f"{tac.path}: skipped {note}", file=sys.stderr)
    return out


def _softness_fit(args) -> int:
    from .softness import write_presses

    presses = _presses_of(args, args.material)
    write_presses(args.out, presses)
    print(f"{len(presses)} presses of {args.material} -> {args.out}")
    return 0


def _read_all(paths):
    from .softness import read_presses

    return [p for path in paths for p in read_presses(path)]


def _softness_train(args) -> int:
    from .softness import SoftnessModel

    presses = _read_all(args.params)
    model = SoftnessModel.train(presses, ridge=args.ridge, prior=_weights(args.prior))
    model.save(args.out)
    print(f"softness model: {dict(zip(model.materials, model.presses))} presses -> {args.out}")
    return 0


def _softness_loo(args) -> int:
    from .softness import leave_one_out
    from .stats import format_confusion

    materials, true, pred, conf = leave_one_out(_read_all(args.params), ridge=args.ridge)
    if args.plot:
        from .plots import plot_confusion

        plot_confusion(conf, materials, args.plot, title="softness, leave-one-out")
        _wrote(f"wrote {args.plot}: leave-one-out confusion table of {int(conf.sum())} presses", True)
    if args.json:
        acc = float(conf.trace() / conf.sum())
        print(json.dumps({"materials": list(materials), "rows": "true", "confusion": conf.tolist(), "accuracy": acc, "true": true, "predicted": pred}))
    else:
        print(format_confusion(conf, materials))
    return 0


def _softness_map(args) -> int:
    import numpy as np

    from .haptic_grid import HapticGrid, map_index
    from .plots import plot_haptic_maps
    from .softness import SoftnessModel, write_presses
    from .stats import entropy_bits

    model = SoftnessModel.load(args.model)
    presses = _presses_of(args)
    x = np.array([p.x_cm for p in presses])
    y = np.array([p.y_cm for p in presses])
    if args.extent:
        x0, x1, y0, y1 = args.extent
        grid = HapticGrid.create(model.materials, (x0, x1), (y0, y1), args.cell_cm)
    else:
        grid = HapticGrid.around(model.materials, x, y, args.cell_cm, margin_cells=args.margin)
    ll = model.press_log_likelihood(presses)
    grid.update(x, y, ll)
    ext = grid.extrapolated(h_floor=args.h_floor)
    os.makedirs(args.out, exist_ok=True)
    arrays = {
        "posterior": grid.posterior, "map": grid.map_index(), "entropy": grid.entropy(), "presses": grid.presses,
        "posterior_extrapolated": ext, "map_extrapolated": map_index(ext), "entropy_extrapolated": entropy_bits(ext),
    }
    for name, arr in arrays.items():
        np.save(os.path.join(args.out, f"{name}.npy"), arr)
    N, A = np.array([q.N for q in presses]), np.array([q.A for q in presses])
    for p, post in zip(presses, np.exp(model.log_posterior(N, A))):
        p.material = model.materials[int(np.argmax(post))]
    write_presses(os.path.join(args.out, "presses.csv"), presses)
    summary = {
        "materials": list(model.materials), "x0_cm": grid.x0, "y0_cm": grid.y0, "cell_cm": grid.cell_cm,
        "shape": list(grid.shape), "presses": len(presses), "explored_cells": int(grid.explored.sum()),
        "mean_entropy_bits": float(arrays["entropy"].mean()), "mean_entropy_extrapolated_bits": float(arrays["entropy_extrapolated"].mean()),
        "h_floor_bits": args.h_floor, "arrays": sorted(f"{n}.npy" for n in arrays),
    }
    with open(os.path.join(args.out, "grid.json"), "w", encoding="utf-8") as f:
        json.dump(summary, f, indent=1)
    plot_haptic_maps(grid, ext, os.path.join(args.out, "maps.png"))
    print(f"{len(presses)} presses on a {grid.shape[0]} x {grid.shape[1]} grid of {args.cell_cm:g} cm; mean entropy "
          f"{summary['mean_entropy_bits']:.3f} -> {summary['mean_entropy_extrapolated_bits']:.3f} bits after extrapolation -> {args.out}")
    return 0


# --- registration -------------------------------------------------------------------
def _register_grasp(sub) -> None:
    g = sub.add_parser("grasp", help="grasp-primitive and task models on Tekscan recordings",
                       description="Grasp primitives from Tekscan windows (histogram Bayes model), and task models over primitive sequences.")
    gs = g.add_subparsers(dest="grasp_command", metavar="STEP", required=True)

    p = gs.add_parser("windows", help="window a recording into a table of region means",
                      description="Cut a Tekscan recording into fixed windows and write, per window, the mean "
                                  "pressure level of each hand region (a CSV table the other steps read).")
    p.add_argument("recording", metavar="RECORDING", help="Tekscan recording (.xml or .mcap) or a run folder")
    p.add_argument("--label", help="primitive label of every window (training runs)")
    p.add_argument("--labels-from", metavar="ANNOTATOR",
                   help="label each window with this annotator's grasp-primitive label of the run (handle annotate, "
                        "handle label); windows no label wholly covers are left out")
    p.add_argument("--out", required=True, metavar="TABLE.csv", help="window table to write")
    _add_window_args(p)
    p.set_defaults(func=_grasp_windows)

    p = gs.add_parser("train", help="learn per-primitive level histograms from labelled tables",
                      description="Learn, per grasp primitive, a histogram of each region's pressure level "
                                  "from labelled window tables (handle grasp windows --label).")
    p.add_argument("--table", nargs="+", action="extend", required=True, metavar="TABLE.csv",
                   help="labelled window tables (repeatable)")
    p.add_argument("--alpha", type=float, default=1.0, help="Laplace pseudo-count per level (default 1)")
    p.add_argument("--prior", help="relative prior weights, e.g. P7=2,P1=1 (unnamed classes weigh 1; default uniform)")
    p.add_argument("--window-ms", type=float, default=500.0, help="window length the tables were made with (stored in the model)")
    p.add_argument("--out", required=True, metavar="grasp.json", help="grasp model to write")
    p.set_defaults(func=_grasp_train)

    for name, fn, text in (("infer", _grasp_infer, "posterior and MAP primitive per window"), ("eval", _grasp_eval, "confusion table on a labelled table or recording")):
        p = gs.add_parser(name, help=text, description=f"The grasp model's {text}: give a window table "
                          "(--table) or a Tekscan RECORDING, which is windowed as the model was trained.")
        p.add_argument("--model", required=True, metavar="grasp.json", help="grasp model (handle grasp train)")
        p.add_argument("--table", metavar="TABLE.csv", help="window table to use (instead of a RECORDING)")
        p.add_argument("recording", nargs="?", metavar="RECORDING", help="Tekscan recording or run folder (instead of --table)")
        p.add_argument("--regions", help="region table for a RECORDING (default: shipped)")
        p.add_argument("--json", action="store_true", help="JSON instead of CSV/text")
        strict_flag(p)
        _add_allow_incomplete(p)
        if name == "infer":
            p.add_argument("--out", help="write the result here instead of stdout")
            p.add_argument("--plot", metavar="PNG", help="plot the primitive sequence over time")
        else:
            p.add_argument("--plot", metavar="PNG", help="plot the confusion table")
        p.set_defaults(func=fn)

    t = gs.add_parser("tasks", help="task models over primitive sequences",
                      description="Task models: a primitive-to-primitive transition matrix per task, learnt "
                                  "from demonstrations, and the task a new demonstration most likely shows.")
    ts = t.add_subparsers(dest="tasks_command", metavar="STEP", required=True)
    p = ts.add_parser("train", help="learn a transition matrix per task",
                      description="Learn a transition matrix per task from demonstrations, each turned into a "
                                  "primitive sequence by the grasp model (or by its labels with --use-labels).")
    p.add_argument("--model", required=True, metavar="grasp.json", help="grasp model (handle grasp train)")
    p.add_argument("--demo", action="append", required=True, metavar="TASK=PATH", help="a demonstration (recording or window table) of TASK; repeat")
    p.add_argument("--alpha", type=float, default=1.0, help="pseudo-count per transition (default 1)")
    p.add_argument("--collapse", action="store_true", help="merge repeated primitives (order, not durations)")
    p.add_argument("--use-labels", action="store_true", help="take the primitive sequence from the table's labels, not the grasp model")
    p.add_argument("--regions", help="region table for recordings (default: shipped)")
    strict_flag(p)
    _add_allow_incomplete(p)
    p.add_argument("--out", required=True, metavar="tasks.json", help="task model to write")
    p.set_defaults(func=_tasks_train)
    p = ts.add_parser("classify", help="which task a demonstration comes from",
                      description="The posterior over the trained tasks of each demonstration, and the most likely task.")
    p.add_argument("--model", required=True, metavar="grasp.json", help="grasp model (handle grasp train)")
    p.add_argument("--tasks", required=True, metavar="tasks.json", help="task model (handle grasp tasks train)")
    p.add_argument("demos", nargs="+", metavar="PATH", help="demonstrations: recordings, run folders or window tables")
    p.add_argument("--use-labels", action="store_true", help="take the primitive sequence from the table's labels, not the grasp model")
    p.add_argument("--regions", help="region table for recordings (default: shipped)")
    p.add_argument("--json", action="store_true", help="print JSON instead of text")
    strict_flag(p)
    _add_allow_incomplete(p)
    p.set_defaults(func=_tasks_classify)


def _register_softness(sub) -> None:
    s = sub.add_parser("softness", help="softness model and haptic map from fingertip pad + tracker recordings",
                       description="Per-press Hertz-like fits, per-material Gaussians, leave-one-out evaluation, probabilistic haptic maps.")
    ss = s.add_subparsers(dest="softness_command", metavar="STEP", required=True)

    p = ss.add_parser("fit", help="fit every press of reference-material runs",
                      description="Pair fingertip pad and tracker recordings of a reference material, find "
                                  "every press and fit its force/indentation curve; one row per press.")
    _add_pairing_args(p)
    p.add_argument("--material", required=True, help="name of the reference material pressed (e.g. soft, hard)")
    p.add_argument("--out", required=True, metavar="PRESSES.csv", help="press table to write")
    p.set_defaults(func=_softness_fit)

    for name, fn, text in (("train", _softness_train, "per-material Gaussians from press tables"), ("loo", _softness_loo, "leave-one-out confusion over the presses")):
        p = ss.add_parser(name, help=text, description=f"Softness model: {text} (tables of handle softness fit).")
        p.add_argument("--params", nargs="+", action="extend", required=True, metavar="PRESSES.csv",
                       help="press tables (repeatable)")
        p.add_argument("--ridge", type=float, default=1e-6, help="relative covariance regularisation (default 1e-6)")
        if name == "train":
            p.add_argument("--prior", help="relative prior weights, e.g. soft=1,hard=2 (default uniform)")
            p.add_argument("--out", required=True, metavar="softness.json", help="softness model to write")
        else:
            p.add_argument("--json", action="store_true", help="print JSON instead of a table")
            p.add_argument("--plot", metavar="PNG", help="plot the confusion table")
        p.set_defaults(func=fn)

    p = ss.add_parser("map", help="probabilistic haptic map of an explored object",
                      description="Classify every press of an exploration and build a grid of material "
                                  "probabilities over the object (arrays, presses.csv, grid.json, maps.png in DIR).")
    p.add_argument("--model", required=True, metavar="softness.json", help="softness model (handle softness train)")
    _add_pairing_args(p)
    p.add_argument("--cell-cm", type=float, default=1.0, help="cell size in cm (default 1)")
    p.add_argument("--extent", type=float, nargs=4, metavar=("X0", "X1", "Y0", "Y1"), help="grid extent in cm (default: around the presses)")
    p.add_argument("--margin", type=int, default=1, help="cells added around the presses (default 1)")
    p.add_argument("--h-floor", type=float, default=1e-3, help="entropy guard for the 1/H weights, bits (default 1e-3)")
    p.add_argument("--out", required=True, metavar="DIR", help="folder to write the map into (created)")
    p.set_defaults(func=_softness_map)


def register(subparsers) -> None:
    """Add the ``grasp`` and ``softness`` commands to the ``handle`` parser."""
    _register_grasp(subparsers)
    _register_softness(subparsers)
