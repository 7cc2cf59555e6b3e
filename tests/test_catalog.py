"""The stream catalog is the single source of layouts: check it is self-consistent."""

import numpy as np
import pytest

from acq_common.errors import HandleError, UnknownStreamError
from formats import catalog


def test_every_device_has_default_streams_in_catalog():
    for device in catalog.DEVICES:
        specs = catalog.device_streams(device)
        assert specs, device
        assert all(s.device == device for s in specs)


@pytest.mark.parametrize("name", sorted(catalog.STREAMS))
def test_channels_match_shape_and_are_unique(name):
    spec = catalog.stream(name)
    assert len(spec.channels) == spec.width
    assert len(set(spec.channels)) == spec.width
    assert spec.empty(3).shape == (3, *spec.shape)
    lo, hi = spec.value_range
    if spec.dtype.kind in "iu":
        info = np.iinfo(spec.dtype)
        assert info.min <= lo < hi <= info.max


def test_layouts_from_the_device_facts():
    assert catalog.stream("tekscan/pressure").shape == (361,)
    assert catalog.stream("cyberglove/joints").width == 22
    assert catalog.stream("cyberglove/joints18").width == 18
    assert catalog.stream("polhemus/pose").shape == (8, 7)
    assert catalog.stream("rubik/taxels").width == 54
    assert catalog.stream("rubik/accel").shape == (6, 3)
    assert catalog.stream("sensing_can/taxels").width == 40
    assert catalog.stream("sensing_can/accel").value_range == (0, 1023)


def test_unknown_names_raise_clear_errors_under_the_root():
    with pytest.raises(UnknownStreamError, match="unknown stream 'tekscan/nope'"):
        catalog.stream("tekscan/nope")
    with pytest.raises(HandleError, match="unknown device 'kinect'"):
        catalog.device_streams("kinect")


def test_footer_close_time_is_taken_at_close(tmp_path):
    import time

    from formats import Header, open_writer

    w = open_writer(tmp_path / "a.xml", Header(device="cyberglove", streams=["cyberglove/joints"]))
    created = w.footer.closed_ns
    before = time.time_ns()
    footer = w.close()
    assert footer.closed_ns >= before > created - 1
