"""How well the pad and the tracker of a softness session line up, and how much misalignment
the softness model would stand.

Run: ``python -m bench.bench_softness_alignment SESSION [--model softness.json]`` on a session
recorded by ``handle demo --protocol softness-object`` (or ``softness-reference``). Prints
numbers; asserts nothing.

The simulated world is deterministic (``acq_synthetic.protocol_worlds``: the run's condition and
item number, on the host's wall clock), so what each stream shows can be matched against it:
per 0.25-s window that shows something (the pad in contact, the tracker moving), the shift
``delta`` for which the world at ``t + delta`` best matches the recorded values (least squares,
searched to 10 µs). ``delta`` is the stream's timing error (negative: its times are late). The
pad and the tracker are paired on ``t_ns``; their difference is what pairing sees. The read
times (``t_read_ns``) are shown beside, for what stamping on them would give.

With ``--model`` it also moves the tracker's times by fixed amounts and counts the presses the
model then gets wrong: the misalignment it would take to spoil a map.
"""

from __future__ import annotations

import argparse
import glob
import json
import os

import numpy as np

WINDOW_S = 0.25
PAD, TRACKER = "tekscan/pressure", "polhemus/pose"
SHIFTS_MS = (-100, -50, -30, -20, -10, 0, 10, 20, 30, 50, 100)


def _signal(name: str, values: np.ndarray) -> np.ndarray:
    if name == PAD:
        return values.reshape(len(values), -1).astype(np.float64).sum(axis=1)
    return values.reshape(len(values), 8, 7)[:, 0, 0:3].astype(np.float64)


def _shift(world, name: str, t: np.ndarray, obs: np.ndarray) -> float:
    def cost(d: float) -> float:
        r = (_signal(name, world.block(name, t + d)) - obs) ** 2
        return float(np.mean(r if r.ndim == 1 else r.sum(axis=1)))

    d, span = 0.0, 0.3
    for step in (0.004, 0.0002, 0.00001):
        ds = np.arange(d - span, d + span + step / 2, step)
        d = float(ds[int(np.argmin([cost(x) for x in ds]))])
        span = step * 1.5
    return d


def _informative(name: str, obs: np.ndarray) -> bool:
    if name == PAD:
        return float(np.max(obs)) >= 40.0  # in contact
    return float(np.ptp(obs, axis=0).max()) >= 0.05  # moving (cm)


def stream_shifts(world, stream, name: str, read: bool = False) -> np.ndarray:
    """Per informative window: the stream's timing error (s) against the world."""
    t = (stream.t_read_ns if read else stream.t_ns) / 1e9
    obs = _signal(name, stream.values)
    out = []
    for a in np.arange(t[0], t[-1], WINDOW_S):
        sel = (t >= a) & (t < a + WINDOW_S)
        if sel.sum() >= 10 and _informative(name, obs[sel]):
            out.append(_shift(world, name, t[sel], obs[sel]))
    return np.array(out)


def _ms(x: np.ndarray) -> str:
    if not len(x):
        return "-"
    return f"median {1e3 * np.median(x):7.2f}, worst {1e3 * x[np.argmax(np.abs(x))]:8.2f}"


def _runs(session: str):
    from importers import load
    from importers.session import pick_files

    meta = json.load(open(os.path.join(session, "session.json"), encoding="utf-8"))
    for run in meta["runs"]:
        folder = os.path.join(session, run["dir"])
        if not os.path.isdir(folder) or not run.get("experiment"):
            continue
        chosen, _ = pick_files(folder)
        recs = [load(p, strict=False) for p in chosen.values()]
        pad = [r for r in recs if len(r.streams.get(PAD, ()))]
        trk = [r for r in recs if len(r.streams.get(TRACKER, ()))]
        if len(pad) == 1 and len(trk) == 1:
            yield run, pad[0], trk[0]


def _world(session: str, run: dict):
    from acq_server.experiment import load_protocol
    from acq_synthetic.protocol_worlds import make_condition_world

    exp = run["experiment"]
    shipped = os.path.join(os.path.dirname(os.path.dirname(os.path.abspath(__file__))), "acq_server", "experiments")
    protocol = load_protocol(os.path.join(shipped, f"{exp['protocol']}.toml"))
    return make_condition_world(protocol.task(exp["task"]).simulation, exp["condition"], seed=int(exp["item"]))


def alignment(session: str) -> None:
    from importers.coverage import issues

    print(f"timing error against the simulated world, per {WINDOW_S:g}-s window (ms; negative: late)")
    for run, pad, trk in _runs(session):
        world = _world(session, run)
        shifts = {}
        for rec, name in ((pad, PAD), (trk, TRACKER)):
            s = rec.streams[name]
            shifts[name] = stream_shifts(world, s, name)
            read = stream_shifts(world, s, name, read=True)
            problems = "; ".join(issues(rec)[:2])
            print(f"  {run['dir']} {name:17s} t_ns {_ms(shifts[name])} | t_read_ns {_ms(read)}"
                  + (f" | {problems}" if problems else ""))
        if len(shifts[PAD]) and len(shifts[TRACKER]):
            mis = np.median(shifts[PAD]) - np.median(shifts[TRACKER])
            print(f"  {run['dir']} pad - tracker (medians): {1e3 * mis:.2f} ms")


def tolerance(session: str, model_path: str) -> None:
    from acq_models.softness import SoftnessModel, fit_presses, pair_streams
    from acq_synthetic.worlds import SoftnessWorld

    model = SoftnessModel.load(model_path)
    print("presses the model gets wrong with the tracker's times moved by (ms):")
    for run, pad, trk in _runs(session):
        world = _world(session, run)
        if not isinstance(world, SoftnessWorld):
            continue
        a, b = pad.streams[PAD], trk.streams[TRACKER]
        row = []
        for d_ms in SHIFTS_MS:
            presses = fit_presses(pair_streams(a.t_ns, a.values, b.t_ns + int(d_ms * 1e6), b.values))
            labels, _ = model.classify(presses)
            wrong = sum(lab != world.obj.name_at(p.x_cm, p.y_cm) for lab, p in zip(labels, presses))
            row.append(f"{d_ms:+d}: {wrong}/{len(presses)}")
        print(f"  {run['dir']} " + ", ".join(row))


def main(argv: list[str] | None = None) -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("session", help="a session folder of handle demo --protocol softness-object (or -reference)")
    p.add_argument("--model", help="a softness model (handle softness train) to count presses wrong per shift")
    args = p.parse_args(argv)
    session = args.session
    if not os.path.exists(os.path.join(session, "session.json")):
        found = [os.path.dirname(f) for f in glob.glob(os.path.join(session, "coordinator", "*", "session.json"))]
        session = found[-1] if found else session
    alignment(session)
    if args.model:
        tolerance(session, args.model)
    print(f"load average: {', '.join(f'{x:.1f}' for x in os.getloadavg())}")


if __name__ == "__main__":
    main()
