"""A coordinator that falls behind drops the oldest statuses from its ring, and says how many.

A real router, coordinator and client (a glove on a pty) publishing 50 statuses a second; the
coordinator's registry is held up for two seconds (its manifest lock taken, as a slow save
would) with a ring of 8.
"""

from __future__ import annotations

import threading

from acq_common.zenoh_config import ZenohSettings
from acq_server import coordinator as coordinator_module
from acq_server.coordinator import Coordinator
from tests.support.zenoh_router import router_endpoint, wait_until  # noqa: F401  (fixture)
from tests.test_client import start_client  # noqa: F401  (fixture)


def test_statuses_dropped_from_a_full_ring_are_counted(tmp_path, router_endpoint, start_client, monkeypatch):
    monkeypatch.setattr(coordinator_module, "STATUS_RING", 8)
    with Coordinator(str(tmp_path / "server"), ZenohSettings(listen=[router_endpoint]), session="s1") as coord:
        start_client("glove", status_period_s=0.02)
        assert coord.wait_for_clients(["glove"], 10)
        wait_until(lambda: coord.registry.get("glove").status.get("seq", 0) > 20, 10, "statuses")
        assert coord.status()["statuses_missed"] == 0
        with coord._doc_lock:  # the registry's thread waits here; the ring fills meanwhile
            threading.Event().wait(2.0)
        wait_until(lambda: coord.status()["statuses_missed"] > 0, 10, "the drops counted")
        st = coord.status()
        assert st["clients"]["glove"]["statuses_missed"] == st["statuses_missed"] >= 50
