"""Streams whose layout comes from their source at run time (the catalog kind of LSL streams).

The devices of the catalog have fixed layouts, declared once in ``formats/catalog.py``.
A *source device* (``catalog.SOURCE_DEVICES``: ``lsl``) learns its streams' channel
count, format, names and units from the source when it opens it. Such a stream is
declared here, in this process's ``catalog.SOURCE_STREAMS``, by the driver that found it,
and travels in every file's header (``config["source_streams"]``, one dict per stream),
so that any reader declares it again before it reads a sample. Everything downstream
then looks it up with ``catalog.stream(name)`` like any catalog stream.

A name holds the layout declared last: readers declare their file's layouts when they open
it, and the streams already read keep theirs. Two files with one name and different layouts
are read one after the other, not at the same time in one process.
"""

from __future__ import annotations

import json
import re
from collections.abc import Iterable, Mapping
from typing import Any

import numpy as np

from acq_common.errors import UnknownStreamError

from .catalog import SOURCE_DEVICES, SOURCE_STREAMS, STREAMS, StreamSpec

CONFIG_KEY = "source_streams"  # where a header's config holds the declarations
INFO_KEY = "source_streams"  # where a source device's info (header, status) holds them, as JSON text
_SAFE = re.compile(r"[^a-z0-9_]+")
# The sample formats a source stream is stored in (both file formats write them exactly);
# a source's integer formats are stored as float64 (exact up to 2**53).
DTYPES = ("float32", "float64")


def safe_signal(text: str) -> str:
    """A stream signal name from a source's own name (``EEG amp 1`` -> ``eeg_amp_1``):
    lower case letters, digits and ``_``, starting with a letter (the XML schema's rule)."""
    out = _SAFE.sub("_", text.strip().lower()).strip("_")
    return out if out[:1].isalpha() else f"s_{out}".rstrip("_")


def make_spec(device: str, signal: str, *, dtype: str, channels: Iterable[str], units: str = "",
              rate_hz: float, description: str = "") -> StreamSpec:
    """The spec of a source stream: one sample is a vector of ``len(channels)`` values.

    Channel names that are empty or repeated are replaced by ``ch<index>`` (a column
    name must be unique).
    """
    if device not in SOURCE_DEVICES:
        raise UnknownStreamError(f"{device!r} is not a source device ({', '.join(SOURCE_DEVICES)})")
    if dtype not in DTYPES:
        raise UnknownStreamError(f"{device}/{signal}: format {dtype!r} is not recorded as samples "
                                 f"(numeric formats: {', '.join(DTYPES)})")
    names = [str(c).strip() for c in channels]
    width = len(str(max(len(names) - 1, 0)))
    seen: set[str] = set()
    out = []
    for i, n in enumerate(names):
        if not n or n in seen:
            n = f"ch{i:0{width}d}"
        seen.add(n)
        out.append(n)
    if not out:
        raise UnknownStreamError(f"{device}/{signal}: a stream needs at least one channel")
    rate = float(rate_hz)
    info = np.iinfo(dtype) if dtype.startswith("int") else np.finfo(dtype)
    return StreamSpec(name=f"{device}/{safe_signal(signal)}", dtype=np.dtype(dtype), shape=(len(out),),
                      channels=tuple(out), units=units, rate_hz=rate, max_rate_hz=rate * 1.5,
                      value_range=(float(info.min), float(info.max)), description=description)


def to_dict(spec: StreamSpec) -> dict[str, Any]:
    """A declaration as a header carries it (JSON-able)."""
    return {"name": spec.name, "dtype": spec.dtype.name, "channels": list(spec.channels), "units": spec.units,
            "rate_hz": spec.rate_hz, "description": spec.description}


def from_dict(d: Mapping[str, Any]) -> StreamSpec:
    """The spec a header's declaration describes."""
    try:
        device, _, signal = str(d["name"]).partition("/")
        spec = make_spec(device, signal, dtype=str(d["dtype"]), channels=list(d["channels"]),
                         units=str(d.get("units", "")), rate_hz=float(d["rate_hz"]),
                         description=str(d.get("description", "")))
    except (KeyError, TypeError, ValueError) as exc:
        raise UnknownStreamError(f"bad source stream declaration {dict(d)!r}: {exc}") from exc
    if spec.name != d["name"]:
        raise UnknownStreamError(f"bad source stream name {d['name']!r}")
    return spec


def declare(spec: StreamSpec) -> StreamSpec:
    """Make ``spec`` known to ``catalog.stream`` in this process.

    The same layout again gives the spec already declared. Another layout under the same
    name (two labs' ``EEG`` streams, read one after the other) replaces it: the file being
    read is read with its own layout, and what was read before keeps its layout
    (``StreamData.spec``).
    """
    if spec.name in STREAMS or spec.device not in SOURCE_DEVICES:
        raise UnknownStreamError(f"{spec.name}: only streams of a source device ({', '.join(SOURCE_DEVICES)}) "
                                 "are declared at run time")
    old = SOURCE_STREAMS.get(spec.name)
    if old is not None and to_dict(old) == to_dict(spec):
        return old
    SOURCE_STREAMS[spec.name] = spec
    return spec


def declare_from_config(config: Mapping[str, Any] | None) -> list[StreamSpec]:
    """Declare the source streams a header's config lists (none for a catalog device)."""
    items = (config or {}).get(CONFIG_KEY) or ()
    if not isinstance(items, (list, tuple)):
        raise UnknownStreamError(f"header config {CONFIG_KEY} is not a list")
    return [declare(from_dict(d)) for d in items]


def declare_from_info(info: Mapping[str, Any] | None) -> list[StreamSpec]:
    """Declare the source streams a device's info lists (``info[INFO_KEY]``, JSON text; what a
    client's status carries, so a live viewer knows the layouts of the samples it is sent)."""
    text = (info or {}).get(INFO_KEY)
    if not text:
        return []
    try:
        items = json.loads(text)
    except (TypeError, ValueError) as exc:
        raise UnknownStreamError(f"device info {INFO_KEY} is not JSON: {exc}") from exc
    return [declare(from_dict(d)) for d in items if isinstance(d, dict) and "name" in d]
