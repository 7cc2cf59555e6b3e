"""NTP status against a real chronyd on loopback, and the kernel's read-only view."""

import time

import pytest

from acq_clients.ntpstatus import kernel_clock_state, ntp_status, query_server
from tests.support.chrony import ChronyServer, chronyd_missing_reason, free_udp_port


@pytest.fixture
def chrony(tmp_path):
    reason = chronyd_missing_reason()
    if reason:
        pytest.skip(reason)
    with ChronyServer(tmp_path / "chrony") as server:
        yield server


def test_query_a_real_chronyd(chrony):
    before = time.time_ns()
    status = query_server("127.0.0.1", port=chrony.port)
    assert status["ok"], status
    assert status["stratum"] == 8  # the configured "local stratum 8"
    # Same kernel clock on both sides: the offset is tiny, the delay below a second.
    assert abs(status["offset_ns"]) < 50_000_000
    assert 0 <= status["delay_ns"] < 1_000_000_000
    assert status["t_ns"] >= before


def test_unreachable_server_is_reported_not_raised():
    status = query_server("127.0.0.1", port=free_udp_port(), timeout=0.2)
    assert status["ok"] is False
    assert status["reason"]


def test_kernel_state_is_read_only_and_complete():
    state = kernel_clock_state()
    assert state["available"]
    assert isinstance(state["synchronised"], bool)
    assert state["maxerror_us"] >= 0


def test_combined_status_without_server():
    status = ntp_status(None)
    assert status["server"] == {"ok": False, "reason": "no NTP server configured"}
    assert "kernel" in status


def test_slew_is_frequency_plus_tick_adjustment():
    from acq_clients.ntpstatus import slew_ppm

    assert slew_ppm(0, 10000, 100) == 0.0
    assert slew_ppm(65536 * 12, 10000, 100) == 12.0  # the PLL's frequency, in 2^-16 ppm
    assert slew_ppm(0, 10050, 100) == 5000.0  # a tick of 10 050 µs: 5000 ppm fast (chronyd's slew of an offset)
    state = kernel_clock_state()
    assert isinstance(state["slew_ppm"], float) and isinstance(state["tick_us"], int)
