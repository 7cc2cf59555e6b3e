"""``handle client DEVICE --lsl-outlet``: every stream of the device also published as an LSL outlet.

LabRecorder and other LSL consumers then see handle's devices (gloves, tracker, tactile
devices) as LSL streams: one outlet per catalog stream, named ``<client id> <stream>``
(type: the device; source id ``handle:<client id>:<stream>``, so a restarted client is
the same source to LSL), with channel labels and units from the catalog in its
description. A sample is pushed as the client reads it, stamped on LSL's clock at its
own instant: its ``t_ns`` (the device clock mapped to the client clock, docs/time.md)
moved onto LSL's clock through the two clocks read together. LSL has no unsigned
formats: uint8 and uint16 samples go out as int16 and int32, uint32 as double64, every
value exact.

Samples flow while the device streams, which is from a run's prepare to its stop.
The outlet uses LSL's own configuration (docs/lsl.md): in a lab, the network's.
"""

from __future__ import annotations

import time
from collections.abc import Callable
from typing import Any

import numpy as np

from acq_common.errors import DeviceOpenError
from formats.catalog import StreamSpec, stream
from formats.frames import Frame

# catalog dtype -> (pylsl channel-format name, dtype pushed)
LSL_FORMATS = {"uint8": ("cf_int16", "int16"), "uint16": ("cf_int32", "int32"), "uint32": ("cf_double64", "float64"),
               "float32": ("cf_float32", "float32"), "float64": ("cf_double64", "float64")}


class LslOutlets:
    """One pylsl outlet per stream, made at a stream's first sample."""

    def __init__(self, client_id: str, clock: Callable[[], int] = time.time_ns) -> None:
        try:
            import pylsl
        except ImportError as exc:
            raise DeviceOpenError("--lsl-outlet needs pylsl (pip install 'handle-acq[lsl]')") from exc
        self.pylsl = pylsl
        self.client_id = client_id
        self.clock = clock
        self.outlets: dict[str, tuple[Any, str]] = {}
        self.pushed: dict[str, int] = {}

    def outlet_name(self, name: str) -> str:
        return f"{self.client_id} {name}"

    def _outlet(self, spec: StreamSpec):
        found = self.outlets.get(spec.name)
        if found is None:
            pylsl = self.pylsl
            cf, push_dtype = LSL_FORMATS[spec.dtype.name]
            info = pylsl.StreamInfo(self.outlet_name(spec.name), spec.device, spec.width, spec.rate_hz,
                                    getattr(pylsl, cf), f"handle:{self.client_id}:{spec.name}")
            chans = info.desc().append_child("channels")
            for label in spec.channels:
                ch = chans.append_child("channel")
                ch.append_child_value("label", label)
                ch.append_child_value("unit", spec.units)
                ch.append_child_value("type", spec.device)
            info.desc().append_child("acquisition").append_child_value("manufacturer", "handle-acq")
            found = self.outlets[spec.name] = (pylsl.StreamOutlet(info), push_dtype)
        return found

    def push(self, frames: list[Frame]) -> None:
        """Push frames (of any streams, in order) to their outlets, stamped on LSL's clock."""
        if not frames:
            return
        lsl_minus_client = self.pylsl.local_clock() - self.clock() / 1e9
        by: dict[str, list[Frame]] = {}
        for f in frames:
            by.setdefault(f.stream, []).append(f)
        for name, fs in by.items():
            spec = stream(name)
            outlet, push_dtype = self._outlet(spec)
            values = np.stack([np.asarray(f.values).reshape(-1) for f in fs]).astype(push_dtype)
            stamps = (np.array([f.t_ns for f in fs], dtype=np.float64) / 1e9 + lsl_minus_client).tolist()
            outlet.push_chunk(values, stamps)
            self.pushed[name] = self.pushed.get(name, 0) + len(fs)


def attach(device, client_id: str, clock: Callable[[], int] = time.time_ns) -> LslOutlets:
    """Publish what ``device`` reads through LSL outlets (its ``read`` pushes each batch as well)."""
    outlets = LslOutlets(client_id, clock)
    read = device.read

    def read_and_publish(timeout: float = 0.1) -> list[Frame]:
        frames = read(timeout)
        outlets.push(frames)
        return frames

    device.read = read_and_publish
    return outlets
