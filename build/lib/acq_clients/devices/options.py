"""Device options given on a command line as ``--option KEY=VALUE`` (driver or simulator)."""

from __future__ import annotations

import json
from typing import Any

from acq_common.errors import DeviceOptionError


def parse_options(items: list[str]) -> dict[str, Any]:
    """``["rate_hz=240", "mode=poll"]`` -> ``{"rate_hz": 240, "mode": "poll"}``.

    A value is read as JSON when it can be (numbers, booleans, lists), else kept as text.
    """
    out: dict[str, Any] = {}
    for item in items:
        key, sep, value = item.partition("=")
        if not sep or not key:
            raise DeviceOptionError(f"--option needs KEY=VALUE, got {item!r}")
        try:
            out[key] = json.loads(value)
        except json.JSONDecodeError:
            out[key] = value
    return out
