"""A device is a set of table entries: every table lists the same devices and streams, and the
code that runs devices reads the tables (a device's transport), not device names."""

from __future__ import annotations

import json

import numpy as np
import pytest

from acq_clients.devices import DRIVERS, driver_transport
from acq_common.errors import ConfigError, UnknownStreamError
from acq_common.transports import CAN, SERIAL, TRANSPORTS, Transport, link_argv, missing_link, transport_of
from acq_console.layout import lab_layout
from acq_console.views import IMAGE_STREAMS, POSE_STREAM, VIEWS, image_of
from acq_synthetic.signals import SIGNALS, SignalSource
from formats.catalog import (
    DEFAULT_STREAMS,
    DEVICE_TITLES,
    DEVICES,
    ENCODED_STREAMS,
    FRAME_DEVICES,
    SOURCE_DEVICES,
    STREAMS,
    StreamSpec,
)
from formats.mcap.ros2_messages import LAYOUTS, NAMED_LAYOUTS, build_layout
from replay.simulators import SIMULATORS, devices_on, simulator_class, simulator_transport


def _devices_of(streams) -> set[str]:
    return {name.split("/", 1)[0] for name in streams}


def _xsd_devices() -> set[str]:
    from pathlib import Path
    from xml.etree import ElementTree

    import formats.xml

    xs = "{http://www.w3.org/2001/XMLSchema}"
    root = ElementTree.parse(Path(formats.xml.__file__).with_name("recording.xsd")).getroot()
    device = next(t for t in root.iter(f"{xs}simpleType") if t.get("name") == "Device")
    return {e.get("value") for e in device.iter(f"{xs}enumeration")}


DEVICE_TABLES = {
    "formats.catalog.DEFAULT_STREAMS": lambda: set(DEFAULT_STREAMS),
    "formats.catalog.DEVICE_TITLES": lambda: set(DEVICE_TITLES),
    "formats.catalog.STREAMS": lambda: _devices_of(STREAMS),
    "acq_clients.devices.DRIVERS": lambda: set(DRIVERS),
    "replay.simulators.SIMULATORS": lambda: set(SIMULATORS),
    "acq_synthetic.signals.SIGNALS": lambda: _devices_of(SIGNALS),
    "formats.mcap.ros2_messages.LAYOUTS": lambda: _devices_of(LAYOUTS),
    "acq_console.views.VIEWS": lambda: _devices_of(VIEWS),
    "formats/xml/recording.xsd Device": _xsd_devices,
}
# A source device (LSL) has a driver and a name in the files' schema, but no fixed streams:
# no signals, MCAP layouts or live views of its own (its layouts come from the source), and its
# simulator, a pylsl outlet, runs only inside a loopback-only namespace, not in the local lab.
# A device of encoded frames (the camera) has a driver and a simulator; its frames have a
# catalog of their own (ENCODED_STREAMS) and an XML schema of their own (formats/camera/); the
# live views show them as pictures.
ALSO_LISTED = {"acq_clients.devices.DRIVERS": set(SOURCE_DEVICES) | set(FRAME_DEVICES),
               "replay.simulators.SIMULATORS": set(FRAME_DEVICES),
               "acq_console.views.VIEWS": set(FRAME_DEVICES),
               "formats/xml/recording.xsd Device": set(SOURCE_DEVICES)}
STREAM_TABLES = {
    "acq_synthetic.signals.SIGNALS": lambda: set(SIGNALS),
    "formats.mcap.ros2_messages.LAYOUTS": lambda: set(LAYOUTS),
    "acq_console.views.VIEWS": lambda: set(VIEWS),
}


@pytest.mark.parametrize("table", DEVICE_TABLES)
def test_every_device_table_lists_the_catalog_devices(table):
    listed = DEVICE_TABLES[table]()
    expected = set(DEVICES) | ALSO_LISTED.get(table, set())
    assert listed == expected, (f"{table}: lacks {sorted(expected - listed)}, "
                                f"has devices the catalog does not: {sorted(listed - expected)}")


ALSO_STREAMS = {"acq_console.views.VIEWS": set(ENCODED_STREAMS)}  # a camera's frames are shown live too


@pytest.mark.parametrize("table", STREAM_TABLES)
def test_every_stream_table_lists_the_catalog_streams(table):
    listed = STREAM_TABLES[table]()
    expected = set(STREAMS) | ALSO_STREAMS.get(table, set())
    assert listed == expected, (f"{table}: lacks {sorted(expected - listed)}, "
                                f"has streams the catalog does not: {sorted(listed - expected)}")


def test_frame_streams_are_shown_as_pictures_and_sample_streams_never():
    from acq_console.views import PICTURE_STREAMS

    assert set(PICTURE_STREAMS) == set(ENCODED_STREAMS)


def test_keyed_tables_name_only_catalog_streams():
    assert set(NAMED_LAYOUTS) <= set(STREAMS), sorted(set(NAMED_LAYOUTS) - set(STREAMS))
    for device, names in DEFAULT_STREAMS.items():
        assert {STREAMS[n].device for n in names} == {device}


@pytest.mark.parametrize("device", DEVICES + FRAME_DEVICES)
def test_a_devices_driver_and_simulator_declare_the_same_transport(device):
    transport = driver_transport(device)
    assert transport in TRANSPORTS.values()
    assert simulator_transport(device) is transport
    assert isinstance(simulator_class(device).has_serial_number, bool)


def test_the_transports_of_todays_devices():
    assert devices_on(CAN) == ("rubik",)
    assert set(devices_on(SERIAL)) == set(DEVICES) - {"rubik"}


def test_a_class_without_a_transport_is_a_clear_error():
    class Nameless:
        pass

    with pytest.raises(ConfigError, match="Nameless declares no transport"):
        transport_of(Nameless)


def test_client_flags_and_missing_options_come_from_the_transport():
    assert link_argv({"port": "/dev/pts/3", "sensors": 18}, SERIAL) == ["--port", "/dev/pts/3", "--option", "sensors=18"]
    assert link_argv({"interface": "virtual", "channel": "x"}, CAN) == ["--can-interface", "virtual", "--can-channel", "x"]
    assert missing_link(CAN, "rubik", {}) is None
    assert missing_link(SERIAL, "cyberglove", {"port": "/dev/pts/3"}) is None
    assert missing_link(SERIAL, "cyberglove", {}).startswith("the cyberglove client reads a serial port: give --port")


# -- signal sources ------------------------------------------------------------------------
def test_a_stream_without_a_signal_is_a_clear_error(monkeypatch):
    monkeypatch.delitem(SIGNALS, "rubik/accel")
    source = SignalSource("rubik")
    source.block("rubik/taxels", np.zeros(2))
    with pytest.raises(UnknownStreamError, match="no synthetic signal for stream 'rubik/accel'"):
        source.block("rubik/accel", np.zeros(2))


@pytest.mark.parametrize("name", STREAMS)
def test_every_signal_is_in_its_streams_range(name):
    spec = STREAMS[name]
    values = SignalSource(spec.device).block(name, np.linspace(0, 3, 50))
    assert values.shape == (50, *spec.shape) and values.dtype == spec.dtype
    finite = values[np.isfinite(values)] if values.dtype.kind == "f" else values
    assert finite.min() >= spec.value_range[0] and finite.max() <= spec.value_range[1]


# -- MCAP layouts --------------------------------------------------------------------------
NEW_STREAM = StreamSpec(
    name="glove2/bend", dtype=np.dtype(np.uint16), shape=(4, 2), channels=tuple(f"f{i}.{a}" for i in range(4)
                                                                            for a in ("a", "b")),
    units="raw", rate_hz=50.0, max_rate_hz=50.0, value_range=(0, 1023), description="A new grid stream.",
    axis_names=(tuple(f"f{i}" for i in range(4)), ("a", "b")),
)


def test_a_stream_without_a_named_layout_gets_one_from_the_catalog():
    lay = build_layout(NEW_STREAM)
    assert lay.schema_name == "handle_msgs/msg/Glove2Bend"
    assert [f.name for f in lay.fields] == ["a", "b"] and "A new grid stream." in lay.schema_text
    values = np.arange(3 * 8, dtype=np.uint16).reshape(3, 4, 2)
    rec = np.zeros(3, lay.dtype)
    lay.fill(rec, values)
    assert np.array_equal(lay.extract(rec), values)
    assert (rec["a"] == values[:, :, 0]).all()


# -- live views and the Foxglove layout ----------------------------------------------------
@pytest.mark.parametrize("name", IMAGE_STREAMS)
def test_every_image_stream_has_an_image_with_each_value_once(name):
    spec = STREAMS[name]
    hi = int(spec.value_range[1])
    for k in range(spec.width):
        values = np.zeros(spec.width, spec.dtype)
        values[k] = hi
        img = image_of(name, values)
        grid = np.frombuffer(img.data, np.uint8)
        assert len(grid) == img.width * img.height and grid.sum() == 255, (name, k)


def test_the_foxglove_layout_shows_each_view_of_the_table():
    layout = lab_layout({d: f"c-{d}" for d in DEVICES + FRAME_DEVICES})
    doc = json.dumps(json.loads(layout))
    for name in IMAGE_STREAMS:
        assert f'"/c-{STREAMS[name].device}/{name}/image"' in doc
        assert json.dumps(VIEWS[name].title) in doc
    for name, view in VIEWS.items():
        if view.pictures and view.title:  # a camera's default stream has an image panel of its own
            assert f'"/c-{name.split("/")[0]}/{name}/image"' in doc and json.dumps(view.title) in doc
        for plot in view.plots:
            assert json.dumps(plot.title) in doc
            for path in plot.paths:
                assert f'"/c-{STREAMS[name].device}/{name}.{path}"' in doc
    assert f'"/c-{STREAMS[POSE_STREAM].device}/{POSE_STREAM}/s1"' in doc


def test_a_view_without_an_image_is_refused():
    with pytest.raises(KeyError, match="cyberglove/joints has no image layout"):
        image_of("cyberglove/joints", np.zeros(22, np.uint8))


# -- the local lab, handle simulate and handle client read the transport ---------------------
def _simulate_args(*argv: str):
    import argparse

    from replay.cli import register

    parser = argparse.ArgumentParser()
    register(parser.add_subparsers())
    return parser.parse_args(["simulate", *argv])


@pytest.fixture
def second_can_device(monkeypatch):
    """A second CAN device, ``cube2``, entered in the tables with the cube's driver, simulator and streams."""
    monkeypatch.setitem(SIMULATORS, "cube2", SIMULATORS["rubik"])
    monkeypatch.setitem(DRIVERS, "cube2", DRIVERS["rubik"])
    return "cube2"


def test_handle_simulate_takes_the_link_flags_of_the_devices_transport(second_can_device):
    from acq_common.errors import SimulateError
    from replay.cli import client_command, simulator_options

    opts = simulator_options(_simulate_args(second_can_device, "--can-interface", "virtual", "--can-channel", "b"))
    assert (opts["interface"], opts["channel"]) == ("virtual", "b")
    with pytest.raises(SimulateError, match="cube2 is a CAN device: use --can-interface/--can-channel"):
        simulator_options(_simulate_args(second_can_device, "--port", "/dev/null"))
    with pytest.raises(SimulateError, match="polhemus is a serial device: use --pty or --port"):
        simulator_options(_simulate_args("polhemus", "--can-channel", "b"))
    assert client_command(second_can_device, {"interface": "virtual", "channel": "b"}) == \
        "handle client cube2 --can-interface virtual --can-channel b"


def test_the_lab_hosts_any_can_device_by_its_transport(second_can_device, tmp_path):
    from replay.lab import LocalLab

    lab = LocalLab(str(tmp_path), devices=(second_can_device,), endpoint="tcp/127.0.0.1:1")
    argv = lab.can_host_argv("c2", second_can_device, {"rate_hz": 50.0})
    assert argv[1:4] == ["-m", "replay.can_host", second_can_device]
    assert argv[argv.index("--rate") + 1] == "50.0"
    assert driver_transport(second_can_device) is CAN and not simulator_class(second_can_device).has_serial_number


class CameraSimulator:
    """A simulator on a kind of link the local lab does not host yet."""

    transport = Transport("v4l2", "V4L2 camera", ())
    has_serial_number = False


def test_the_lab_refuses_a_transport_it_cannot_host(monkeypatch, tmp_path):
    from acq_common.errors import LabError
    from replay.lab import LocalLab

    monkeypatch.setitem(SIMULATORS, "camera", (__name__, "CameraSimulator"))
    lab = LocalLab(str(tmp_path), devices=("camera",))
    with pytest.raises(LabError, match="camera: the local lab has no way yet to host a simulator on a V4L2 camera link"):
        lab._start_client("camera", "camera", None)
    assert not list(tmp_path.iterdir())  # nothing started, nothing written


# A second CAN device entered in the tables of every process of a local lab: Python imports
# ``sitecustomize`` from PYTHONPATH when it starts, before any of the lab's programs runs.
SECOND_CAN_DEVICE = '''
import acq_clients.devices as drivers
import formats.catalog as catalog
import replay.simulators as simulators

catalog.DEVICES += ("cube2",)
catalog.DEFAULT_STREAMS["cube2"] = catalog.DEFAULT_STREAMS["rubik"]
catalog.DEVICE_TITLES["cube2"] = "second cube"
drivers.DRIVERS["cube2"] = drivers.DRIVERS["rubik"]
simulators.SIMULATORS["cube2"] = simulators.SIMULATORS["rubik"]
'''


@pytest.mark.slow
def test_a_second_can_device_records_beside_the_cube_in_the_local_lab(tmp_path, monkeypatch):
    import formats.catalog as catalog
    from replay.demo import summarize
    from replay.lab import LocalLab

    site = tmp_path / "site"
    site.mkdir()
    (site / "sitecustomize.py").write_text(SECOND_CAN_DEVICE)
    monkeypatch.setenv("PYTHONPATH", str(site))
    monkeypatch.setattr(catalog, "DEVICES", (*catalog.DEVICES, "cube2"))  # ... and in this process
    monkeypatch.setitem(catalog.DEFAULT_STREAMS, "cube2", catalog.DEFAULT_STREAMS["rubik"])
    monkeypatch.setitem(DRIVERS, "cube2", DRIVERS["rubik"])
    monkeypatch.setitem(SIMULATORS, "cube2", SIMULATORS["rubik"])

    with LocalLab(str(tmp_path / "lab"), devices=("rubik", "cube2"), can_bus="virtual") as lab:
        assert lab.can_bus_used == "virtual"
        hosts = {cid: c.process.args for cid, c in lab.clients.items()}
        lab.record(2.0, name="two-cubes")
        lab.collect()
        session = lab.session_dir
    for cid in ("rubik", "cube2"):
        assert hosts[cid][1:4] == ["-m", "replay.can_host", cid], hosts[cid]
    rows, problems = summarize(session)
    assert not problems, problems
    assert sorted(r.client for r in rows) == ["cube2", "rubik"]
    for r in rows:
        assert r.verdict.startswith("complete"), (r.client, r.verdict)
        assert r.samples > 0 and r.dropped == 0 and r.parse_errors == 0, r
