"""The Device base's shared stamping of records read together."""

import numpy as np

from acq_clients.devices.base import ARRIVAL_WINDOW, Device


class Bare(Device):
    """The smallest concrete driver: only the stamping of the base is under test."""

    device = "sensing_can"

    def _open(self): ...
    def _start(self): ...
    def _stop(self): ...
    def _close(self): ...
    def _read_internal(self, timeout):
        return []


def _reads(dev, period_ns, per_read, reads, start=10**18):
    """Stamps of ``reads`` reads of ``per_read`` records arriving every ``period_ns``."""
    out = []
    for k in range(1, reads + 1):
        out += dev.spread_stamps(per_read, start + k * per_read * period_ns, 10_000_000)
    return np.array(out)


def test_records_read_together_are_spread_by_the_configured_period():
    dev = Bare()
    dev.start()
    t = _reads(dev, 10_000_000, 4, 50)
    assert (np.diff(t) == 10_000_000).all()


def test_records_read_together_stay_inside_the_time_since_the_previous_read():
    dev = Bare()
    dev.start()
    a = dev.spread_stamps(3, 1_000_000_000, 10_000_000)
    b = dev.spread_stamps(3, 1_006_000_000, 10_000_000)  # 6 ms later, 3 more records
    assert a == [980_000_000, 990_000_000, 1_000_000_000]
    assert b == [1_002_000_000, 1_004_000_000, 1_006_000_000]  # 2 ms apart, not 10: they came after a


def test_times_only_increase():
    dev = Bare()
    dev.start()
    a = dev.spread_stamps(2, 1_000_000_000, 10_000_000)
    b = dev.spread_stamps(1, 1_000_000_000, 10_000_000)  # a read at the same instant (a coarse clock)
    assert b[0] == a[-1] + 1


def test_a_device_ten_times_faster_than_configured_is_stamped_at_its_pace():
    dev = Bare()
    dev.start()
    t = _reads(dev, 1_000_000, 8, 4 * ARRIVAL_WINDOW // 8)  # configured 10 ms, arriving every 1 ms
    tail = np.diff(t[-200:])
    assert abs(np.median(tail) - 1_000_000) < 50_000
    dev.start()  # a new start forgets the pace learnt before
    assert dev.spread_stamps(2, 2 * 10**18, 10_000_000) == [2 * 10**18 - 10_000_000, 2 * 10**18]


def test_command_line_options_are_json_when_they_can_be(capsys):
    import pytest

    from acq_clients.devices.options import parse_options
    from acq_common.errors import DeviceOptionError
    from acq_console.main import main as handle

    assert parse_options(["rate_hz=240", "binary=false", "output=[2,7]", "mode=poll", "note=a=b"]) == {
        "rate_hz": 240, "binary": False, "output": [2, 7], "mode": "poll", "note": "a=b"}
    with pytest.raises(DeviceOptionError, match="--option needs KEY=VALUE, got 'rate'"):
        parse_options(["rate"])
    # both commands that take device options report it the same way
    assert handle(["simulate", "cyberglove", "--option", "=1"]) == 1
    assert "--option needs KEY=VALUE, got '=1'" in capsys.readouterr().err
    assert handle(["client", "cyberglove", "--port", "loop://", "--option", "rate"]) == 1
    assert "--option needs KEY=VALUE, got 'rate'" in capsys.readouterr().err


def test_a_device_counting_ten_times_as_fast_has_ten_times_the_nominal_rates():
    # a replay at speed 10: the coordinator judges the run's sample count at this rate
    plain, fast = Bare(), Bare(clock_scale=10.0)
    assert plain.device_rates() == fast.device_rates() == plain.nominal_rates()
    assert fast.nominal_rates() == {s: 10 * r for s, r in plain.nominal_rates().items()}
