"""``handle explore simulate|compare|perception|live``: the active-exploration experiments.

Handlers import numpy and the models inside themselves so that
``handle --help`` stays fast.
"""

from __future__ import annotations

import argparse
import json
import os
import sys

from acq_common.zenoh_config import add_zenoh_args

PLOT_ITERATIONS = (0, 10, 50, 100)


def _progress(total: int, what: str):
    if not sys.stderr.isatty():
        return None

    def show(done: int) -> None:
        print(f"\r{what}: run {done}/{total}", end="\n" if done == total else "", file=sys.stderr, flush=True)

    return show


def _config(args, without=None):
    from .target import TargetConfig

    return TargetConfig.without(args.without if without is None else without, ties=args.ties, saliency_mode=args.saliency)


def _plot_iterations(text: str, iterations: int) -> list[int]:
    from acq_common.errors import ModelError

    try:
        ks = sorted({int(v) for v in text.split(",") if v.strip()})
    except ValueError as exc:
        raise ModelError(f"--plot-iterations takes comma-separated iteration numbers, got {text!r}") from exc
    if any(k < 0 for k in ks):
        raise ModelError("--plot-iterations must be >= 0")
    return [k for k in ks if k < iterations] + ([iterations - 1] if any(k >= iterations for k in ks) and iterations > 0 else [])


def _write_plots(args, layout, sims) -> list[str]:
    """Gamma curves of every simulation, visit heat maps, and the decisions of run ``--plot-run``."""
    import numpy as np

    from .experiments import sem
    from .plots import plot_decision, plot_gamma_curves, plot_grid, plot_visits

    os.makedirs(args.plot, exist_ok=True)
    out = []
    name = lambda s: "full" if not s.config.off else "-" + "".join(s.config.off)  # noqa: E731
    path = os.path.join(args.plot, f"gamma_{args.task}.png")
    plot_gamma_curves({name(s): (s.gamma.mean(0), sem(s.gamma)) for s in sims}, path, title=f"{args.task}: mean Gamma over {args.runs} runs")
    out.append(path)
    target = layout.task_material(args.task)
    for s in sims:
        counts = np.bincount(np.concatenate([r.path for r in s.runs]), minlength=layout.n_cells).reshape(layout.shape)
        path = os.path.join(args.plot, f"visits_{args.task}_{name(s)}.png")
        plot_visits(layout, counts, layout.border_cells(target), path, title=f"{args.task} {name(s)}: visits")
        out.append(path)
        run = s.runs[args.plot_run]
        path = os.path.join(args.plot, f"grid_{args.task}_{name(s)}_run{args.plot_run}.png")
        plot_grid(layout, run, path, layout.materials)
        out.append(path)
        for k in sorted(run.kept):
            path = os.path.join(args.plot, f"attention_{args.task}_{name(s)}_run{args.plot_run}_k{k}.png")
            plot_decision(layout, run, k, path)
            out.append(path)
    return out


def _run(args, config):
    from acq_common.errors import ModelError
    from acq_synthetic.exploration_world import load_layout

    from .experiments import simulate

    layout = load_layout(args.layout)
    if args.plot and not 0 <= args.plot_run < args.runs:
        raise ModelError(f"--plot-run must be a run number in 0..{args.runs - 1}")
    keep = _plot_iterations(args.plot_iterations, args.iterations) if args.plot else ()
    sim = simulate(layout, args.task, config, runs=args.runs, iterations=args.iterations, seed=args.seed, noise_frac=args.noise_frac,
                   keep=keep, keep_runs={args.plot_run}, progress=_progress(args.runs, f"{args.task} {'-' + ''.join(config.off) if config.off else 'full'}"))
    return layout, sim


def _text_summary(s: dict) -> str:
    lines = [f"task {s['task']} (borders of {s['material']}, {s['border_cells']} cells), without: {', '.join(s['without']) or 'nothing'}; "
             f"{s['runs']} runs x {s['iterations']} iterations, seed {s['seed']}, noise {s['noise_frac']:g}",
             "iteration  Gamma mean (cm)   SEM"]
    n = s["iterations"]
    for k in sorted({*range(0, n + 1, max(1, n // 10)), n}):
        lines.append(f"{k:9d}  {s['gamma_mean'][k]:15.1f}  {s['gamma_sem'][k]:6.1f}")
    lines.append(f"border share {s['border_share']:.3f} ± {s['border_share_sem']:.3f}; distinct cells {s['distinct_cells']:.1f} ± {s['distinct_cells_sem']:.1f}")
    lines.append(f"perception over every probe: accuracy {s['accuracy']:.3f}")
    return "\n".join(lines)


def _simulate(args) -> int:
    layout, sim = _run(args, _config(args))
    summary = sim.summary()
    summary["layout"] = layout.source
    print(json.dumps(summary) if args.json else _text_summary(summary))
    if args.plot:
        files = _write_plots(args, layout, [sim])
        print(f"{len(files)} plots -> {args.plot}", file=sys.stderr if args.json else sys.stdout)
    return 0


def _compare(args) -> int:
    from .target import TERMS

    sims = []
    for off in ((), *((t,) for t in TERMS)):
        layout, sim = _run(args, _config(args, off))
        sims.append(sim)
    rows = [s.summary() for s in sims]
    if args.json:
        print(json.dumps({"task": args.task, "layout": layout.source, "configurations": rows}))
    else:
        print(f"task {args.task}: {args.runs} paired runs x {args.iterations} iterations, seed {args.seed}")
        print("configuration  Gamma(end) mean   SEM  border share  distinct cells")
        for s in rows:
            label = "full" if not s["without"] else "-" + "".join(s["without"])
            print(f"{label:13s}  {s['gamma_mean'][-1]:15.1f}  {s['gamma_sem'][-1]:5.1f}  {s['border_share']:12.3f}  {s['distinct_cells']:14.1f}")
    if args.plot:
        files = _write_plots(args, layout, sims)
        print(f"{len(files)} plots -> {args.plot}", file=sys.stderr if args.json else sys.stdout)
    return 0


def _perception(args) -> int:
    import numpy as np

    from acq_synthetic.exploration_world import MATERIALS, load_layout

    from ..stats import format_confusion
    from .experiments import perception_test

    materials = load_layout(args.layout).materials if args.layout else MATERIALS
    conf = perception_test(materials, runs=args.runs, samples=args.samples, noise_frac=args.noise_frac, seed=args.seed)
    acc = float(np.trace(conf) / conf.sum())
    if args.json:
        print(json.dumps({"materials": list(materials), "rows": "true", "columns": "perceived", "samples": args.samples, "runs": args.runs,
                          "noise_frac": args.noise_frac, "seed": args.seed, "confusion": conf.tolist(), "accuracy": acc}))
    else:
        print(format_confusion(conf, materials))
    if args.plot:
        from ..plots import plot_confusion

        plot_confusion(conf, list(materials), args.plot, title=f"perception, {args.samples} sample(s), noise {args.noise_frac:g}")
        print(f"confusion plot -> {args.plot}", file=sys.stderr if args.json else sys.stdout)
    return 0


def _live(args) -> int:
    from .live import run_live_cli

    return run_live_cli(args)


def _common(p: argparse.ArgumentParser) -> None:
    p.add_argument("--layout", metavar="FILE", help="layout file (JSON, kind handle.exploration_layout; default: the shipped stand-in layout)")
    p.add_argument("--seed", type=int, default=2017, help="seed of the start cells and the sensor noise (default 2017)")
    p.add_argument("--noise-frac", type=float, default=0.5, help="sensor noise std as a fraction of the material's mean feature (default 0.5, the thesis's mu/2)")
    p.add_argument("--json", action="store_true", help="print one JSON object instead of text")


def _sim_args(p: argparse.ArgumentParser) -> None:
    p.add_argument("--task", required=True, help="task of the layout (the default layout: T1 plush, T2 silicone, T3 wood borders)")
    p.add_argument("--runs", type=int, default=100, help="paired runs from random starts (default 100)")
    p.add_argument("--iterations", type=int, default=100, help="iterations per run: 1 + this many probes (default 100)")
    _common(p)
    p.add_argument("--ties", choices=("first", "random"), default="first", help="equal scores: first cell in row-major order, or at random (default first)")
    p.add_argument("--saliency", choices=("masked", "literal"), default="masked", help="saliency over unexplored neighbours: masked (default) or literal")
    p.add_argument("--plot", metavar="DIR", help="write PNG plots here: Gamma curves, visit heat maps, the grid and the attention maps of one run")
    p.add_argument("--plot-run", type=int, default=0, help="run whose grid and attention maps are plotted (default 0)")
    p.add_argument("--plot-iterations", default=",".join(map(str, PLOT_ITERATIONS)), help="iterations whose attention maps are plotted (default 0,10,50,100)")


def _live_args(p: argparse.ArgumentParser) -> None:
    p.add_argument("--model", required=True, metavar="softness.json", help="softness model whose materials the grid holds")
    p.add_argument("--material", required=True, help="task material: the exploration follows its borders")
    p.add_argument("--extent", type=float, nargs=4, required=True, metavar=("X0", "X1", "Y0", "Y1"), help="workspace in tracker cm")
    p.add_argument("--cell-cm", type=float, default=1.0, help="cell size in cm (default 1)")
    p.add_argument("--client", default="*", help="client id whose live streams are used (default: any)")
    p.add_argument("--station", type=int, default=1, help="tracker station on the fingertip (1-based, default 1)")
    p.add_argument("--z-sign", type=float, default=1.0, choices=(1.0, -1.0), help="+1 when pressing in increases z (Liberty default), -1 for Z up")
    p.add_argument("--pad", help="fingertip pad table (JSON; default: the shipped 4 x 4 index pad)")
    p.add_argument("--off", type=float, default=4.0, help="c_P above this is contact (default 4)")
    p.add_argument("--on", type=float, default=40.0, help="a contact counts as a press when c_P reaches this (default 40)")
    p.add_argument("--min-samples", type=int, default=4, help="fewest samples in a press phase (default 4)")
    p.add_argument("--without", nargs="+", action="extend", default=[], metavar="TERM", help="terms switched off: R, S, I, U")
    p.add_argument("--presses", type=int, default=0, help="stop after this many presses (default: run until Ctrl-C)")
    p.add_argument("--exit-with-stdin", action="store_true",
                   help="stop when standard input closes: for an exploration started by another program "
                        "(handle demo --scenario explore does this)")
    add_zenoh_args(p)


def register(subparsers) -> None:
    """Add the ``explore`` command to the ``handle`` parser."""
    e = subparsers.add_parser("explore", help="active haptic exploration with touch attention (simulated world, live streams)",
                              description="Where to touch next: material perception, shape matching, inhibition of return, uncertainty and saliency fused into a posterior over cells.")
    es = e.add_subparsers(dest="explore_command", metavar="STEP", required=True)

    p = es.add_parser("simulate", help="exploration runs in the simulated world: Gamma per iteration, border share, perception",
                      description="Explore a simulated object many times with the attention model (or an ablation, "
                                  "--without) and print how fast it finds the material borders: Gamma per iteration, "
                                  "the share of touches on a border, the perception accuracy.")
    _sim_args(p)
    p.add_argument("--without", nargs="+", action="extend", default=[], metavar="TERM",
                   help="switch terms off for an ablation: R (shape), S (saliency), I (inhibition), U (uncertainty)")
    p.set_defaults(func=_simulate)

    p = es.add_parser("compare", help="the full model and each single-term ablation on the same paired runs (Fig 7.16)",
                      description="Run the full attention model and each model with one term switched off on the "
                                  "same paired runs, and print Gamma at the end, its SEM, the border share and the "
                                  "distinct cells touched per configuration.")
    _sim_args(p)
    p.set_defaults(func=_compare)

    p = es.add_parser("perception", help="the perception test: confusion of noisy texture/compliance probes (Tables 7.3, 7.4)",
                      description="Probe each material with noisy texture and compliance readings and print the "
                                  "confusion table of what was perceived (rows true, columns perceived).")
    p.add_argument("--samples", type=int, default=1, help="probes fused per trial (the thesis: 1 and 5; default 1)")
    p.add_argument("--runs", type=int, default=400, help="trials per material (default 400)")
    _common(p)
    p.add_argument("--plot", metavar="PNG", help="plot the confusion table")
    p.set_defaults(func=_perception)

    p = es.add_parser("live", help="explore on a lab's live Tekscan + Liberty streams; publish the next target on Zenoh",
                      description="Detect presses on the live fingertip-pad and tracker samples, update the haptic grid with the softness "
                                  "model, and publish the next target, the grid and the attention map after every press.")
    _live_args(p)
    p.set_defaults(func=_live)
