"""A simulated LSL device: a pylsl outlet of a known signal on a clock of its own, and markers.

``python -m replay.sim_lsl --epoch-ns T0 ...`` publishes sample ``k`` (values from
``acq_synthetic.source_signal``) at the true instant ``T0 + k / rate``, stamped on a device
clock that is ``--offset-s`` ahead of LSL's clock and runs ``--drift-ppm`` fast — as a
device with a crystal of its own stamps. With ``--markers NAME`` a markers outlet sends
``m<j>`` at ``T0 + j * marker-every`` stamped on LSL's clock (as stimulus software does).
A restarted simulator with the same ``--epoch-ns`` goes on where the time says: sample
``k`` always means the same instant, so a test knows every sample's truth.

LSL multicasts: this program is for a loopback-only network namespace
(bench/lsl_netns.py), never for a lab network.
"""

from __future__ import annotations

import argparse
import signal
import sys
import time

from acq_synthetic.source_signal import source_block

CHUNK_S = 0.01  # samples are pushed this often (a device's USB transfer)


def parse_args(argv: list[str] | None = None) -> argparse.Namespace:
    p = argparse.ArgumentParser(prog="python -m replay.sim_lsl", description=__doc__.split("\n\n")[0])
    p.add_argument("--name", default="EEG", help="stream name")
    p.add_argument("--type", default="EEG", help="stream type")
    p.add_argument("--channels", type=int, default=8, help="channel count")
    p.add_argument("--rate", type=float, default=250.0, help="nominal rate, Hz")
    p.add_argument("--format", choices=("float32", "double64"), default="float32", help="channel format")
    p.add_argument("--epoch-ns", type=int, required=True, help="Unix ns of sample 0's true instant")
    p.add_argument("--offset-s", type=float, default=0.0, help="device clock minus LSL clock, seconds")
    p.add_argument("--drift-ppm", type=float, default=0.0, help="how much faster the device clock runs, ppm")
    p.add_argument("--markers", default="", help="also a markers outlet of this name")
    p.add_argument("--marker-every", type=float, default=0.5, help="seconds between markers")
    p.add_argument("--source-id", default="sim-lsl-1", help="the outlets' source id")
    p.add_argument("--seconds", type=float, default=0.0, help="stop after this long (0: on SIGTERM)")
    return p.parse_args(argv)


def main(argv: list[str] | None = None) -> int:
    import pylsl

    a = parse_args(argv)
    fmt = pylsl.cf_float32 if a.format == "float32" else pylsl.cf_double64
    info = pylsl.StreamInfo(a.name, a.type, a.channels, a.rate, fmt, a.source_id)
    chans = info.desc().append_child("channels")
    for c in range(a.channels):
        ch = chans.append_child("channel")
        ch.append_child_value("label", "index" if c == 0 else f"C{c}")
        ch.append_child_value("unit", "count" if c == 0 else "microvolts")
        ch.append_child_value("type", a.type)
    outlet = pylsl.StreamOutlet(info)
    marks = None
    if a.markers:
        marks = pylsl.StreamOutlet(pylsl.StreamInfo(a.markers, "Markers", 1, pylsl.IRREGULAR_RATE,
                                                    pylsl.cf_string, a.source_id + "-markers"))
    stop = []
    signal.signal(signal.SIGTERM, lambda *_: stop.append(1))
    signal.signal(signal.SIGINT, lambda *_: stop.append(1))
    # LSL's clock at the epoch: local_clock() and the Unix clock read together
    lsl_at_epoch = pylsl.local_clock() - (time.time_ns() - a.epoch_ns) / 1e9
    scale = 1.0 + a.drift_ppm * 1e-6
    dtype = "float32" if a.format == "float32" else "float64"
    k = max(0, int((time.time_ns() - a.epoch_ns) * a.rate // 1e9))
    j = max(0, int((time.time_ns() - a.epoch_ns) / 1e9 // a.marker_every) + 1)
    print(f"sim_lsl streaming from sample {k}", flush=True)
    end = time.monotonic() + a.seconds if a.seconds else None
    while not stop and (end is None or time.monotonic() < end):
        due = int((time.time_ns() - a.epoch_ns) * a.rate // 1e9) + 1  # samples whose instant has passed
        if due > k:
            n = due - k
            stamps = [lsl_at_epoch + a.offset_s + (k + i) / a.rate * scale for i in range(n)]
            outlet.push_chunk(source_block(k, n, a.channels, a.rate, dtype), stamps)
            k = due
        while marks is not None and a.epoch_ns + j * a.marker_every * 1e9 <= time.time_ns():
            marks.push_sample([f"m{j}"], lsl_at_epoch + j * a.marker_every)
            j += 1
        time.sleep(CHUNK_S)
    print(f"sim_lsl stopped at sample {k}", flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
