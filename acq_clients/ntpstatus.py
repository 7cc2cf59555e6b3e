"""The client's NTP status, written into every recording.

Two views, both read-only (nothing here can change the clock):

- an NTP query to the configured server (ntplib): offset, delay, stratum,
  reference id, leap indicator — what the server thinks of our clock;
- the kernel's discipline state (``adjtimex`` with ``modes = 0``, which only
  reads): synchronised or not, estimated and maximum error, frequency.
"""

from __future__ import annotations

import ctypes
import ctypes.util
import functools
import os
import sys
import time
from typing import Any

_TIME_STATES = {0: "ok", 1: "insert_leap", 2: "delete_leap", 3: "leap_in_progress", 4: "leap_done", 5: "error"}
STA_UNSYNC = 0x0040
STA_NANO = 0x2000
# A clock slewed faster than this is reported (status and files): beyond any crystal's drift and
# beyond the kernel PLL's own 500 ppm frequency limit, so it is a tick adjustment (chronyd
# corrects a large offset so, up to 83 333 ppm) and the run's sample times stretch or shrink
# by as much (docs/time.md).
SLEW_WARN_PPM = 500.0


class _Timeval(ctypes.Structure):
    _fields_ = [("tv_sec", ctypes.c_long), ("tv_usec", ctypes.c_long)]


class _Timex(ctypes.Structure):
    # struct timex from <sys/timex.h> (Linux); ctypes applies the C alignment.
    _fields_ = [
        ("modes", ctypes.c_uint),
        ("offset", ctypes.c_long),
        ("freq", ctypes.c_long),
        ("maxerror", ctypes.c_long),
        ("esterror", ctypes.c_long),
        ("status", ctypes.c_int),
        ("constant", ctypes.c_long),
        ("precision", ctypes.c_long),
        ("tolerance", ctypes.c_long),
        ("time", _Timeval),
        ("tick", ctypes.c_long),
        ("ppsfreq", ctypes.c_long),
        ("jitter", ctypes.c_long),
        ("shift", ctypes.c_int),
        ("stabil", ctypes.c_long),
        ("jitcnt", ctypes.c_long),
        ("calcnt", ctypes.c_long),
        ("errcnt", ctypes.c_long),
        ("stbcnt", ctypes.c_long),
        ("tai", ctypes.c_int),
        ("_reserved", ctypes.c_int * 11),
    ]


@functools.cache
def _libc() -> ctypes.CDLL:
    # Loaded once: find_library runs ``ldconfig -p`` in a subprocess (a fork of the whole
    # client process), which every prepare and stop of every client would pay.
    return ctypes.CDLL(ctypes.util.find_library("c") or "libc.so.6", use_errno=True)


def preload() -> None:
    """Load libc now (a client does when it starts), not at the first prepare: with many
    clients of a process preparing at once, each ran its own ``ldconfig`` (a fork of the
    whole process) before the cache held the library."""
    if sys.platform.startswith("linux"):
        _libc()


def kernel_clock_state() -> dict[str, Any]:
    """The kernel's clock discipline state, read with ``adjtimex(modes=0)``."""
    if not sys.platform.startswith("linux"):
        return {"available": False, "reason": f"adjtimex not available on {sys.platform}"}
    libc = _libc()
    tx = _Timex()
    tx.modes = 0  # read only: never adjusts the clock
    state = libc.adjtimex(ctypes.byref(tx))
    if state < 0:
        return {"available": False, "reason": f"adjtimex failed: errno {ctypes.get_errno()}"}
    hz = os.sysconf("SC_CLK_TCK") if hasattr(os, "sysconf") else 100
    return {
        "available": True,
        "slew_ppm": round(slew_ppm(tx.freq, tx.tick, hz), 3),
        "tick_us": tx.tick,
        "offset_ns": tx.offset if tx.status & STA_NANO else tx.offset * 1000,
        "state": _TIME_STATES.get(state, str(state)),
        "synchronised": not (tx.status & STA_UNSYNC),
        "status_bits": tx.status,
        "maxerror_us": tx.maxerror,
        "esterror_us": tx.esterror,
        "freq_ppm": tx.freq / 65536.0,
        "tai_offset_s": tx.tai,
    }


def slew_ppm(freq: int, tick_us: int, hz: int = 100) -> float:
    """How fast the kernel runs the clock off true rate, in ppm: the PLL frequency (``freq``, in
    2^-16 ppm) plus a tick adjusted away from its nominal ``1e6 / hz`` µs."""
    nominal = 1_000_000 / hz
    return freq / 65536.0 + (tick_us - nominal) / nominal * 1e6


def query_server(server: str, *, port: int = 123, timeout: float = 1.0) -> dict[str, Any]:
    """One NTP query; the result says ``ok: False`` with the reason if it failed."""
    import ntplib

    t0 = time.time_ns()
    try:
        resp = ntplib.NTPClient().request(server, version=4, port=port, timeout=timeout)
    except (ntplib.NTPException, OSError) as exc:
        return {"ok": False, "server": f"{server}:{port}", "reason": str(exc) or type(exc).__name__, "t_ns": t0}
    return {
        "ok": True,
        "server": f"{server}:{port}",
        "t_ns": t0,
        "offset_ns": int(resp.offset * 1e9),
        "delay_ns": int(resp.delay * 1e9),
        "stratum": resp.stratum,
        "leap": resp.leap,
        "ref_id": ntplib.ref_id_to_text(resp.ref_id, resp.stratum),
        "root_dispersion_ns": int(resp.root_dispersion * 1e9),
    }


def ntp_status(server: str | None, *, port: int = 123, timeout: float = 1.0) -> dict[str, Any]:
    """Both views together: ``{"server": ..., "kernel": ...}`` (server ``None``: not configured)."""
    return {
        "server": query_server(server, port=port, timeout=timeout) if server else {"ok": False, "reason": "no NTP server configured"},
        "kernel": kernel_clock_state(),
    }
