"""A system clock the kernel slews fast (seen: 5000 ppm for 11 minutes) is reported in the
client's status and in the run's files, from when it begins to when it ends.

This machine's clock must never be slewed, so the client reads a kernel state that slews:
everything else (router, coordinator, client, device on a pty, files) is real.
"""

from __future__ import annotations

from importers import load
from tests.support.zenoh_router import router_endpoint, wait_until  # noqa: F401  (fixture)
from tests.test_client import STREAM, _wait_run_closed, coord, start_client  # noqa: F401  (fixtures)


def test_a_slewing_clock_is_reported_in_status_and_files(coord, start_client, tmp_path):
    from acq_clients.ntpstatus import kernel_clock_state

    slew = [0.0]
    client = start_client("glove", kernel_clock=lambda: {**kernel_clock_state(), "slew_ppm": slew[0]})
    assert coord.wait_for_clients(["glove"], 10)
    res = coord.run_start(name="slew", at_s=0.3)
    assert res["state"] == "running"
    wait_until(lambda: client.received.get(STREAM, 0) > 50, 10, "samples")
    slew[0] = 5000.0
    assert coord.registry.wait(lambda c: (c["glove"].status.get("clock_slew") or {}).get("ppm") == 5000.0, 10)
    warning = coord.registry.get("glove").status["clock_slew"]["warning"]
    assert "+5000 ppm" in warning
    slew[0] = 3.0
    assert coord.registry.wait(lambda c: c["glove"].status.get("clock_slew") is None, 10)
    coord.run_stop(at_s=0.3)
    _wait_run_closed(coord, "glove", 1)
    for sfx in ("xml", "mcap"):
        rec = load(tmp_path / "glove" / "s1" / "run-001" / f"glove.{sfx}")
        flags = [(r.fields.get("flag"), (r.fields.get("kernel") or {}).get("slew_ppm")) for r in rec.clock
                 if r.kind == "ntp" and r.phase == "run"]
        assert flags == [("slew", 5000.0), ("slew_end", 3.0)], flags
