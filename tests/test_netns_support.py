"""The namespaced lab network works, is isolated, and cleans up after itself."""

import subprocess
import sys

import pytest

from tests.support.chrony import ChronyServer, chronyd_missing_reason
from tests.support.netns import LabNetwork, netns_missing_reason

pytestmark = pytest.mark.netns


@pytest.fixture
def lab():
    reason = netns_missing_reason()
    if reason:
        pytest.skip(reason)
    with LabNetwork(["coord", "c1"], subnet="10.231.8") as net:
        yield net


LISTENER = (
    "import socket, sys; s = socket.socket(); s.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1); "
    "s.bind((sys.argv[1], 17447)); s.listen(8); print('ready', flush=True)\n"
    "while True:\n    c, _ = s.accept(); c.close()"
)
CONNECT = "import socket, sys; socket.create_connection((sys.argv[1], 17447), timeout=1).close()"


def _reaches(net, host, addr):
    return net.run(host, [sys.executable, "-c", CONNECT, addr], capture_output=True, timeout=20).returncode == 0


def test_hosts_reach_each_other_and_host_route_is_blackholed(lab):
    server = lab.popen("coord", [sys.executable, "-c", LISTENER, lab.addr["coord"]], stdout=subprocess.PIPE, text=True)
    try:
        assert server.stdout.readline().strip() == "ready"
        assert _reaches(lab, "c1", lab.addr["coord"])
        routes = subprocess.run(["ip", "route", "show", "type", "blackhole"], capture_output=True, text=True).stdout
        assert "10.231.8.0/24" in routes
        lab.cut("c1")
        assert not _reaches(lab, "c1", lab.addr["coord"])
        lab.mend("c1")
        assert _reaches(lab, "c1", lab.addr["coord"])
    finally:
        server.kill()
        server.wait()


def test_chronyd_serves_inside_a_namespace(lab, tmp_path):
    reason = chronyd_missing_reason()
    if reason:
        pytest.skip(reason)
    with ChronyServer(tmp_path / "ntp", address=lab.addr["coord"], port=11123, netns=lab.ns["coord"], allow="10.231.8.0/24"):
        probe = (
            "from acq_clients.ntpstatus import query_server; import sys; "
            f"s = query_server('{lab.addr['coord']}', port=11123); print(s); sys.exit(0 if s['ok'] else 1)"
        )
        res = lab.run("c1", [sys.executable, "-c", probe], capture_output=True, text=True, timeout=30)
        assert res.returncode == 0, res.stdout + res.stderr


def test_everything_is_removed_on_close():
    reason = netns_missing_reason()
    if reason:
        pytest.skip(reason)
    net = LabNetwork(["a"], subnet="10.231.22")
    with net:
        names = set(net.ns.values()) | {net.switch}
    listed = subprocess.run(["ip", "netns", "list"], capture_output=True, text=True).stdout
    assert not any(n in listed for n in names)
    routes = subprocess.run(["ip", "route", "show", "type", "blackhole"], capture_output=True, text=True).stdout
    assert "10.231.22.0/24" not in routes
