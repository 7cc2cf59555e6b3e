"""Clock-offset estimation and alignment error against a known skew, on loopback.

    python -m bench.bench_timesync [--seconds 60] [--offset-ms 250] [--drift-ppm 50] [--probe-period 5]
                                   [--raw-probes 500]

A real coordinator (``handle server`` process) and a real acquisition client (in
this process, a CyberGlove simulator on a pty) whose clock runs ``--offset-ms``
ahead and ``--drift-ppm`` fast of the system clock, in software
(:func:`acq_clients.clocksync.skewed_clock`; the device driver stamps samples
with the same clock). Every process shares the kernel clock, so the true
offset (coordinator minus client clock) is known at every client instant.

One run of ``--seconds`` is recorded; then

- every offset record in the file (one min-delay estimate per probe burst) is
  compared with the true offset at its instant, next to its error bound;
- the file's offset records are fitted with :func:`importers.align.fit_clock`
  and the fitted offset at every sample time is compared with the truth:
  p50/p99/max of the alignment error (target < 0.5 ms);
- the fitted drift is compared with the true one, and the aligned first and
  last samples with the scheduled start and stop;
- ``--raw-probes`` single probes (no min-delay filter) from this process with
  the client's clock are compared with the truth and their delay/2 bounds.

Prints numbers; asserts nothing.
"""

from __future__ import annotations

import argparse
import os
import sys
import tempfile
import threading
import time

import numpy as np

REPO = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
sys.path.insert(0, REPO)

from replay.processes import Proc, endpoint  # noqa: E402

CID = "skewed"
STREAM = "cyberglove/joints"


class TrueSkew:
    """The truth behind ``skewed_clock(offset_ns, drift_ppm)``: c = t + offset + (t - t0) * s."""

    def __init__(self, offset_ns: int, drift_ppm: float) -> None:
        from acq_clients.clocksync import skewed_clock

        self.offset_ns = offset_ns
        self.s = drift_ppm * 1e-6
        first: list[int] = []

        def base() -> int:
            t = time.time_ns()
            if not first:
                first.append(t)  # skewed_clock reads its base once at creation: that is t0
            return t

        self.clock = skewed_clock(offset_ns, drift_ppm, base=base)
        self.t0 = first[0]

    def offset_at(self, client_ns: np.ndarray) -> np.ndarray:
        """True coordinator-minus-client offset (ns, float) at client times ``client_ns``."""
        u = (np.asarray(client_ns, dtype=np.int64) - self.offset_ns - self.t0).astype(np.float64)
        return -self.offset_ns - u * self.s / (1 + self.s)

    @property
    def drift_ppm(self) -> float:
        """d(offset)/d(client time), in ppm."""
        return -self.s / (1 + self.s) * 1e6


def _call(z, settings, op: str, **fields):
    from acq_common import messages

    return messages.call(z, messages.Keys(settings.prefix).coord_cmd, op, timeout=30, **fields)


def _wait(pred, timeout: float, what: str) -> None:
    deadline = time.monotonic() + timeout
    while not pred():
        if time.monotonic() > deadline:
            raise SystemExit(f"timed out after {timeout:g} s waiting for {what}")
        time.sleep(0.1)


def raw_probes(z, settings, clock, n: int) -> list:
    """``n`` single 4-timestamp probes of the coordinator's time service, stamped with ``clock``."""
    from acq_clients.clocksync import Probe
    from acq_common import messages

    key = messages.Keys(settings.prefix).time
    out = []
    for _ in range(n):
        t1 = clock()
        r = messages.call(z, key, "time", timeout=1.0)
        t4 = clock()
        out.append(Probe(t1, int(r["t2"]), int(r["t3"]), t4))
    return out


def record(tmp: str, skew: TrueSkew, seconds: float, probe_period: float, n_raw: int):
    """One run with a skewed client, then ``n_raw`` raw probes with the same clock.

    Returns (MCAP path, run_start reply, run_stop reply, raw probes).
    """
    import zenoh

    from acq_clients.client import AcqClient
    from acq_clients.client_options import ClientOptions
    from acq_clients.devices import driver_class
    from acq_common.zenoh_config import ZenohSettings
    from replay.simulators import open_simulator

    ep = endpoint()
    server = Proc(["server", "--listen", ep, "--data", os.path.join(tmp, "server"), "--session", "ts"],
                  os.path.join(tmp, "server.log"))
    sim = open_simulator("cyberglove", rate_hz=100).start()
    stop = threading.Event()
    thread = None
    try:
        server.wait_log("coordinator ready", timeout=30)
        dev = driver_class("cyberglove")(port=sim.driver_config["port"], rate_hz=100, clock=skew.clock)
        settings = ZenohSettings(connect=[ep])
        opts = ClientOptions(client_id=CID, data_dir=os.path.join(tmp, CID), zenoh=settings,
                             probe_period_s=probe_period, clock=skew.clock)
        thread = threading.Thread(target=AcqClient(dev, opts).serve, args=(stop,), name="skewed-client", daemon=True)
        thread.start()
        with zenoh.open(settings.client_config(wait=False)) as z:
            def idle() -> bool:
                c = _call(z, settings, "status")["clients"].get(CID) or {}
                return c.get("state") == "idle"
            _wait(idle, 60, "the client to register")
            time.sleep(2 * probe_period)  # not a measurement wait: let the client's start-up probes settle
            started = _call(z, settings, "run_start", name="timesync", at_s=1.0, clients=None)
            end = time.monotonic() + 1.0 + seconds
            while time.monotonic() < end - 0.5:
                time.sleep(min(1.0, end - 0.5 - time.monotonic()))
            stopped = _call(z, settings, "run_stop", at_s=0.5)
            probes = raw_probes(z, settings, skew.clock, n_raw)
    finally:
        stop.set()
        if thread is not None:
            thread.join(timeout=15)
        sim.stop()
        server.close()
    return os.path.join(tmp, CID, "ts", "run-001", f"{CID}.mcap"), started, stopped, probes


def _ms(x) -> str:
    return f"{x / 1e6:.3f}"


def report_raw(probes: list, skew: TrueSkew) -> None:
    """Every single probe (no min-delay filter) against the truth at its midpoint."""
    if not probes:
        return
    mid = np.array([(p.t1 + p.t4) // 2 for p in probes], dtype=np.int64)
    err = np.abs(np.array([p.offset_ns for p in probes]) - skew.offset_at(mid))
    bound = np.array([p.delay_ns for p in probes], dtype=float) / 2
    print(f"\n{len(probes)} single probes from this process (the client's clock, no filter): "
          f"error p50 {np.percentile(err, 50) / 1e6:.3f} ms, p99 {np.percentile(err, 99) / 1e6:.3f} ms, "
          f"max {err.max() / 1e6:.3f} ms; bound (delay/2) p50 {np.percentile(bound, 50) / 1e6:.3f} ms, "
          f"max {bound.max() / 1e6:.3f} ms; within bound {np.sum(err <= bound)}/{len(err)}")


def report(path: str, skew: TrueSkew, started: dict, stopped: dict) -> None:
    from importers import load
    from importers.align import align_recording, fit_clock, offset_records

    rec = load(path)
    recs = offset_records(rec.clock)
    print(f"client clock: {skew.offset_ns / 1e6:+.1f} ms, {skew.s * 1e6:+.1f} ppm; "
          f"{len(rec.streams[STREAM])} samples, {len(recs)} offset records, footer {rec.footer.closed}")
    print("\nper-probe estimates (min-delay of each burst) vs truth, ms:")
    print(f"  {'phase':<8} {'t (s)':>7} {'estimate':>12} {'truth':>12} {'error':>8} {'bound':>7}  in bound")
    t_first = recs[0].t_ns
    errs, bounds = [], []
    for r in recs:
        truth = float(skew.offset_at(np.array([r.t_ns]))[0])
        err = r.offset_ns - truth
        errs.append(err)
        bounds.append(r.error_ns)
        print(f"  {r.phase:<8} {(r.t_ns - t_first) / 1e9:7.2f} {_ms(r.offset_ns):>12} {_ms(truth):>12} "
              f"{err / 1e6:+8.3f} {_ms(r.error_ns):>7}  {'yes' if abs(err) <= r.error_ns else 'NO'}")
    errs_a, bounds_a = np.abs(errs), np.array(bounds, dtype=float)
    print(f"  probe error: p50 {np.percentile(errs_a, 50) / 1e6:.3f} ms, max {errs_a.max() / 1e6:.3f} ms; "
          f"bound: p50 {np.percentile(bounds_a, 50) / 1e6:.3f} ms, max {bounds_a.max() / 1e6:.3f} ms; "
          f"within bound {np.sum(errs_a <= bounds_a)}/{len(errs_a)}")

    fit = fit_clock(rec.clock)
    t = rec.streams[STREAM].t_ns
    fit_err = np.abs(fit.offset_at(t) - skew.offset_at(t))
    print(f"\nfit: offset {fit.offset_ns / 1e6:+.3f} ms at t_ref, drift {fit.drift_ppm:+.3f} ppm "
          f"(true {skew.drift_ppm:+.3f}), {fit.n_used} used, {fit.n_rejected} rejected, "
          f"residual rms {fit.residual_rms_ns / 1e6:.3f} ms")
    print(f"alignment error at every sample ({len(t)}): p50 {np.percentile(fit_err, 50) / 1e6:.3f} ms, "
          f"p99 {np.percentile(fit_err, 99) / 1e6:.3f} ms, max {fit_err.max() / 1e6:.3f} ms  (target < 0.5 ms)")

    aligned = align_recording(rec).streams[STREAM].t_ns
    start, stop = started["at_ns"], stopped["at_ns"]
    print(f"aligned first sample {(aligned[0] - start) / 1e6:+.2f} ms after the scheduled start, "
          f"last {(aligned[-1] - stop) / 1e6:+.2f} ms from the scheduled stop (one period is 10 ms)")


def main(argv: list[str] | None = None) -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--seconds", type=float, default=60.0, help="length of the recorded run")
    ap.add_argument("--offset-ms", type=float, default=250.0, help="client clock ahead of the system clock")
    ap.add_argument("--drift-ppm", type=float, default=50.0, help="client clock running fast by this much")
    ap.add_argument("--probe-period", type=float, default=5.0, help="seconds between the client's probe bursts")
    ap.add_argument("--raw-probes", type=int, default=500, help="single probes after the run (0 = none)")
    args = ap.parse_args(argv)
    skew = TrueSkew(int(args.offset_ms * 1e6), args.drift_ppm)
    with tempfile.TemporaryDirectory(prefix="bench-timesync-") as tmp:
        path, started, stopped, probes = record(tmp, skew, args.seconds, args.probe_period, args.raw_probes)
        report(path, skew, started, stopped)
        report_raw(probes, skew)


if __name__ == "__main__":
    main()
