"""A lab of four hosts in network namespaces: the coordinator and a real chronyd on
one, three acquisition clients of different devices on the others, each on its own
(software-skewed) clock. Two runs are recorded with the operator commands given on
the coordinator host, collected, imported, checked file by file and aligned.

The device simulators run in this process on pseudo-terminals (ptys are not
network objects, so a client in another namespace opens them like a local
serial port); every Zenoh and NTP packet stays inside the namespaces.
"""

from __future__ import annotations

import json
import os
import re
import select
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from importers import load, load_session
from importers.align import align_recording
from tests.support.chrony import ChronyServer, chronyd_missing_reason
from tests.support.netns import LabNetwork, netns_missing_reason
from tests.support.zenoh_router import REPO, Proc, first_instant, wait_until

pytestmark = [pytest.mark.netns, pytest.mark.slow]

ZENOH_PORT = 7447
NTP_PORT = 123
RATE_HZ = 100.0
PERIOD_NS = int(1e9 / RATE_HZ)
SLACK_NS = 5_000_000  # clock-sync and start-cut error allowed on top of one sample period
LOAD_SLACK_NS = 25_000_000  # read latency in a stamp: four hosts' processes on a loaded 2-core machine
FIT_NS = 1_000_000  # error of the aligned timebase (the benchmark measures ~0.01 ms), on top of each
# client's own offset error bound, which limits where it can cut
SESSION = "s1"
ZENOH_LOG_LINE = re.compile(r"\d{4}-\d\d-\d\dT\d\d:\d\d:\d\d\.\d+Z ")  # tracing's format, not ours

# client id -> (host, device, simulated clock offset in ms)
CLIENTS = {
    "glove": ("h1", "cyberglove", 250.0),
    "can": ("h2", "sensing_can", -120.0),
    "grip": ("h3", "tekscan", 0.0),
}


# A status reader on the coordinator host: one Zenoh session for the whole test, one
# "status" call per input line, one JSON line out (a ``handle status`` process per poll
# would spend a core on interpreter start-up and disturb the recordings).
STATUS_READER = """
import json, sys
import zenoh
from acq_common import messages
from acq_common.zenoh_config import ZenohSettings

settings = ZenohSettings(connect=[sys.argv[1]])
with zenoh.open(settings.client_config(wait=False)) as z:
    print("ready", flush=True)
    for _ in sys.stdin:
        try:
            reply = messages.call(z, messages.Keys(settings.prefix).coord_cmd, "status", timeout=5)
        except Exception as exc:
            reply = {"error": f"{type(exc).__name__}: {exc}"}
        print(json.dumps(reply), flush=True)
"""


class NetLab:
    """Coordinator, chronyd and clients spread over namespaced hosts; torn down in order.

    Processes go first (by pid), then chronyd, then the simulators, then the
    namespaces and the host's blackhole route.
    """

    def __init__(self, tmp: Path, hosts: list[str], subnet: str) -> None:
        self.tmp = tmp
        self.net = LabNetwork(hosts, subnet=subnet)
        self.endpoint = ""
        self.server: Proc | None = None
        self.chrony: ChronyServer | None = None
        self.clients: dict[str, Proc] = {}
        self.sims: dict[str, object] = {}
        self._procs: list[Proc] = []
        self._reader: subprocess.Popen | None = None

    def __enter__(self) -> "NetLab":
        self.net.__enter__()
        self.endpoint = f"tcp/{self.net.addr['coord']}:{ZENOH_PORT}"
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    @property
    def server_dir(self) -> Path:
        return self.tmp / "server"

    def client_dir(self, cid: str) -> Path:
        return self.tmp / f"client-{cid}"

    def _start(self, host: str, args: list[str], log_name: str) -> Proc:
        p = Proc(args, str(self.tmp / log_name), wrap=self.net.cmd(host, []))
        self._procs.append(p)
        return p

    def start_server(self, *extra: str) -> Proc:
        # a private network inside namespaces, without credentials (tests/test_security.py has those)
        self.server = self._start("coord", ["server", "--listen", self.endpoint, "--data", str(self.server_dir),
                                            "--session", SESSION, "--insecure-open-network", *extra], "server.log")
        self.server.wait_log("coordinator ready", timeout=30)
        return self.server

    def start_chrony(self) -> ChronyServer:
        self.chrony = ChronyServer(self.tmp / "chrony", address=self.net.addr["coord"], port=NTP_PORT,
                                   netns=self.net.ns["coord"], allow=f"{self.net.subnet}.0/24").start()
        return self.chrony

    def start_client(self, cid: str, host: str, device: str, *extra: str, rate_hz: float = RATE_HZ) -> Proc:
        from replay.simulators import open_simulator

        sim = self.sims[cid] = open_simulator(device, rate_hz=rate_hz).start()
        args = ["client", device, "--id", cid, "--connect", self.endpoint, "--data", str(self.client_dir(cid)),
                "--port", sim.driver_config["port"], "--rate", f"{rate_hz:g}", *extra]
        p = self.clients[cid] = self._start(host, args, f"{cid}.log")
        return p

    def operator(self, *args: str, timeout: float = 60) -> subprocess.CompletedProcess:
        """A ``handle`` operator command run on the coordinator host."""
        return self.net.run("coord", [sys.executable, "-m", "acq_console.main", *args, "--connect", self.endpoint],
                            capture_output=True, text=True, cwd=REPO, timeout=timeout)

    def status(self) -> dict:
        """The coordinator's status (``{}`` when it did not answer)."""
        if self._reader is None:
            self._reader = self.net.popen("coord", [sys.executable, "-c", STATUS_READER, self.endpoint], cwd=REPO,
                                          stdin=subprocess.PIPE, stdout=subprocess.PIPE, bufsize=0)
            assert self._readline(30) == b"ready\n", "the status reader did not start"
        self._reader.stdin.write(b"\n")
        reply = json.loads(self._readline(10) or b"{}")
        return {} if "error" in reply else reply

    def _readline(self, timeout: float) -> bytes:
        ready, _, _ = select.select([self._reader.stdout], [], [], timeout)
        if not ready:
            raise AssertionError(f"the status reader gave no answer within {timeout:g} s")
        return self._reader.stdout.readline()

    def client_state(self, cid: str) -> str:
        return (self.status().get("clients", {}).get(cid) or {}).get("state", "")

    def wait_states(self, cids, state: str, timeout: float = 30.0) -> None:
        def ok() -> bool:
            clients = self.status().get("clients", {})
            return all((clients.get(c) or {}).get("state") == state for c in cids)
        try:
            wait_until(ok, timeout, f"{', '.join(cids)} {state}", poll=0.2)
        except AssertionError as exc:
            raise AssertionError(f"{exc}{self._exits()}") from None

    def _exits(self) -> str:
        return "".join(f"\n{p.args[:2]} exited {p.p.returncode}:\n{p.log()[-1500:]}"
                       for p in self._procs if p.p.poll() is not None)

    def log_tails(self, lines: int = 12) -> str:
        """The last ``lines`` lines of each process's own log (Zenoh's, if RUST_LOG turned it on, left
        out), for a failure message: which side lost what, and when."""
        out = []
        for p in self._procs:
            own = [x for x in p.log().splitlines() if x.strip() and not ZENOH_LOG_LINE.match(x)]
            state = "running" if p.p.poll() is None else f"exited {p.p.returncode}"
            out.append(f"\n--- {os.path.basename(p.log_path)} ({state}):\n" + "\n".join(own[-lines:]))
        return "".join(out)

    def wait(self, pred, timeout: float, what: str, poll: float = 0.1) -> None:
        """``wait_until``, failing with the tails of every process's log."""
        try:
            wait_until(pred, timeout, what, poll=poll)
        except AssertionError as exc:
            raise AssertionError(f"{exc}{self.log_tails()}") from None

    def manifest(self) -> dict:
        return json.loads((self.server_dir / SESSION / "session.json").read_text())

    def close(self) -> None:
        try:
            if self._reader is not None:
                self._reader.kill()
                self._reader.wait()
            for p in reversed(self._procs):
                try:
                    p.close()
                except AssertionError:
                    pass
            if self.chrony is not None:
                self.chrony.stop()
            for sim in self.sims.values():
                sim.stop()
        finally:
            self.net.close()


def require_netns() -> None:
    reason = netns_missing_reason()
    if reason:
        pytest.skip(reason)


@pytest.fixture
def netlab(tmp_path):
    require_netns()
    reason = chronyd_missing_reason()
    if reason:
        pytest.skip(reason)
    with NetLab(tmp_path, ["coord", "h1", "h2", "h3"], subnet="10.231.20") as lab:
        yield lab


def _record_run(lab: NetLab, name: str, min_samples: int = 200) -> None:
    out = lab.operator("run", "start", "--name", name, "--at", "+1s")
    assert out.returncode == 0, out.stdout + out.stderr
    lab.wait_states(CLIENTS, "recording", timeout=20)

    def enough() -> bool:
        clients = lab.status().get("clients", {})
        return all(min(run_counts(clients.get(c), _streams(c))) >= min_samples for c in CLIENTS)
    wait_until(enough, 30, f"{min_samples} samples from every client in run {name}", poll=0.3)
    out = lab.operator("run", "note", f"{name} recorded across three hosts")
    assert out.returncode == 0, out.stdout + out.stderr
    out = lab.operator("run", "stop", "--at", "+0.5s")
    assert out.returncode == 0, out.stdout + out.stderr
    assert out.stdout.count("closed clean") == len(CLIENTS), out.stdout


def run_counts(client: dict | None, streams) -> list[int]:
    """Samples written so far in the open run, per stream, from a client's status."""
    run = ((client or {}).get("status") or {}).get("run") or {}
    return [(run.get("counts") or {}).get(s, {}).get("count", 0) for s in streams]


def _streams(cid: str) -> tuple[str, ...]:
    from formats.catalog import DEFAULT_STREAMS

    return DEFAULT_STREAMS[CLIENTS[cid][1]]


def test_three_hosts_two_runs_collect_import_align(netlab):
    lab = netlab
    lab.start_chrony()
    lab.start_server()
    ntp = f"{lab.net.addr['coord']}:{NTP_PORT}"
    for cid, (host, device, offset_ms) in CLIENTS.items():
        lab.start_client(cid, host, device, "--ntp-server", ntp, "--probe-period", "1",
                         "--simulate-clock-offset-ms", f"{offset_ms:g}")
    lab.wait_states(CLIENTS, "idle", timeout=60)
    st = lab.status()
    out = lab.operator("status")
    assert out.returncode == 0 and "session s1" in out.stdout, out.stdout + out.stderr
    for cid, (_, device, _) in CLIENTS.items():
        assert st["clients"][cid]["device"] == device
        assert any(line.split()[:3] == [cid, "idle", device] for line in out.stdout.splitlines()), out.stdout

    for name in ("pour", "shake"):
        _record_run(lab, name)

    out = lab.operator("collect")
    assert out.returncode == 0, out.stdout + out.stderr
    assert sum(line.split()[2:3] == ["copied"] for line in out.stdout.splitlines()) == 2 * 2 * len(CLIENTS), out.stdout

    manifest = lab.manifest()
    assert [r["name"] for r in manifest["runs"]] == ["pour", "shake"]
    for r in manifest["runs"]:
        assert r["state"] == "stopped" and r["notes"][0]["text"] == f"{r['name']} recorded across three hosts"
    session = load_session(lab.server_dir / SESSION)
    assert sorted(session.runs) == [1, 2] and session.clients == sorted(CLIENTS)
    assert not session.problems
    for run_meta in manifest["runs"]:
        run = session[run_meta["number"]]
        assert sorted(run.alternates) == sorted(CLIENTS)  # the XML twin of every MCAP file was collected
        for cid in CLIENTS:
            _check_recording(run[cid], cid, run_meta, ntp)
            _check_twin(run[cid], load(run.alternates[cid]))
            _check_same_as_client(lab, cid, run.dir)
        _check_alignment(run, run_meta)


def _check_recording(rec, cid: str, run_meta: dict, ntp_server: str) -> None:
    _, device, offset_ms = CLIENTS[cid]
    assert rec.device == device and rec.header.client_id == cid and rec.header.session_id == SESSION
    assert rec.footer is not None and rec.footer.closed == "clean", f"{cid}: {rec.footer}"
    assert rec.footer.dropped == 0 and rec.footer.parse_errors == 0
    for name in _streams(cid):
        s = rec.streams[name]
        assert len(s) > 150 and rec.footer.streams[name].count == len(s)
        assert np.all(np.diff(s.seq) == 1), f"{cid} {name}: gap in seq"
        assert np.all(np.diff(s.t_ns) > 0), f"{cid} {name}: times not increasing"
        assert run_meta["clients"][cid]["counts"][name]["count"] == len(s)
    ntp = [r for r in rec.clock if r.kind == "ntp"]
    assert {r.phase for r in ntp} == {"prepare", "stop"}, ntp
    for r in ntp:
        server = r.fields["server"]
        assert server["ok"], f"{cid}: NTP query failed: {server}"
        assert server["server"] == ntp_server
        assert server["stratum"] == 8  # chronyd's "local stratum 8"
        assert abs(server["offset_ns"]) < 50_000_000  # ntplib asks with the unskewed system clock
        assert r.fields["kernel"]["available"]
    offsets = [r for r in rec.clock if r.kind == "offset"]
    assert {"prepare", "run", "stop"} <= {r.phase for r in offsets}
    for r in offsets:
        # the estimate undoes the simulated skew (offset = coordinator minus client clock)
        assert abs(r.offset_ns + offset_ms * 1e6) <= r.error_ns + 1_000_000, r
        assert 0 <= r.error_ns < 10_000_000, r


def _check_twin(mcap_rec, xml_rec) -> None:
    assert xml_rec.footer.closed == "clean"
    for name, s in mcap_rec.streams.items():
        x = xml_rec.streams[name]
        assert np.array_equal(s.t_ns, x.t_ns) and np.array_equal(s.seq, x.seq)
        assert np.array_equal(s.values, x.values), f"{name}: XML and MCAP values differ"


def _check_same_as_client(lab: NetLab, cid: str, run_dir: str) -> None:
    for sfx in ("xml", "mcap"):
        collected = lab.server_dir / SESSION / run_dir / f"{cid}.{sfx}"
        original = lab.client_dir(cid) / SESSION / run_dir / f"{cid}.{sfx}"
        assert collected.read_bytes() == original.read_bytes(), f"{collected} differs from the client's file"


def _check_alignment(run, run_meta: dict) -> None:
    start, stop = run_meta["scheduled_start_ns"], run_meta["scheduled_stop_ns"]
    firsts, grid, lasts, bound = {}, {}, {}, {}
    for cid in CLIENTS:
        rec = run[cid]
        aligned = align_recording(rec)
        # a client cuts at the start with its own offset estimate: only as exact as that estimate's bound
        cut_err = max((r.error_ns or 0) for r in rec.clock if r.kind == "offset")
        offset_ms = CLIENTS[cid][2]
        assert abs(aligned.clock_fit.offset_ns + offset_ms * 1e6) < 2_000_000, aligned.clock_fit
        for name, s in aligned.streams.items():
            raw0 = int(rec.streams[name].t_ns[0])
            what = f"{cid} {name}"
            firsts[what] = t0 = int(s.t_ns[0])
            grid[what] = first_instant(s.t_ns, s.seq, PERIOD_NS)
            lasts[what] = int(s.t_ns[-1])
            bound[what] = FIT_NS + cut_err
            assert abs((raw0 - t0) - offset_ms * 1e6) < 2_000_000  # the raw file is on the skewed clock

    def ms(d: dict) -> str:
        return ", ".join(f"{k} {(v - start) / 1e6:+.1f}" for k, v in d.items())
    # the instants the devices took their first samples: one period + a few ms apart, right after the start
    spread = max(grid.values()) - min(grid.values())
    assert spread <= PERIOD_NS + SLACK_NS, f"first samples {spread / 1e6:.1f} ms apart (ms after start: {ms(grid)})"
    # No device starts late. Its first instant may precede the start, though: a client cuts by
    # its stamps (read times), so a sample taken just before the start and read after it is
    # kept (4 ms early seen on a loaded run). That side is bounded on the stamps, below.
    for what, t0 in grid.items():
        assert t0 < start + PERIOD_NS + SLACK_NS, f"{what} starts {(t0 - start) / 1e6:+.1f} ms late"
    # the stamps themselves, read latency included
    spread = max(firsts.values()) - min(firsts.values())
    assert spread <= PERIOD_NS + LOAD_SLACK_NS, f"first stamps {spread / 1e6:.1f} ms apart (ms after start: {ms(firsts)})"
    for what, t0 in firsts.items():
        assert start - bound[what] <= t0 < start + PERIOD_NS + LOAD_SLACK_NS, f"{what} starts {(t0 - start) / 1e6:+.1f} ms off"
    for what, t1 in lasts.items():
        assert stop - PERIOD_NS - LOAD_SLACK_NS < t1 < stop + bound[what], f"{what} ends {(t1 - stop) / 1e6:+.1f} ms off"
