"""A whole lab on one machine: a coordinator with its embedded router on loopback,
device simulators, and one acquisition client per device.

Each device is started by its transport (the ``transport`` its simulator
declares, :mod:`acq_common.transports`), never by its name. Serial devices are
simulated on pseudo-terminals, each simulator in a process of its own
(:mod:`replay.sim_host`: devices do not wait for each other), and their clients
run as separate processes (``handle client ...``), exactly as on separate lab
computers. CAN devices run on a real SocketCAN ``vcan0`` when this kernel has one
(each client in its own process); otherwise on python-can's ``virtual`` bus,
which exists only inside one process, so each CAN device's simulator and client
then share a process of their own (:mod:`replay.can_host`).
:attr:`LocalLab.can_bus_used` says which. A simulated camera, like a serial
device, runs in a process of its own and serves its frames on a loopback
address (:mod:`replay.sim_camera`) its client opens with ``--device``. A client whose device
has several nodes (a camera recording of a stereo pair, or of colour and depth) is given a
list of sources: one simulator each, every one in a process of its own, opened by the one
client together (the simulator class's ``joint_config`` of their driver configurations).

``handle demo`` and ``handle replay`` are built on this.
"""

from __future__ import annotations

import json
import logging
import os
import socket
import subprocess
import sys
import threading
import time
import uuid
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from acq_common.errors import LabError
from acq_common.transports import CAMERA, CAN, SERIAL, link_argv
from acq_common.zenoh_config import ZenohSettings
from acq_server.coordinator import Coordinator
from formats.catalog import DEVICES
from replay.sim_host import SimProcess
from replay.simulators import simulator_class, simulator_transport

log = logging.getLogger("handle.lab")
UNTIL_POLL_S = 0.01  # how often a run that ends on a condition looks at it
# The links whose simulator the lab runs in a process of its own (replay.sim_host), its client
# reaching it at the link its driver_config names (a new pty; a loopback camera address).
OWN_PROCESS_TRANSPORTS = (SERIAL, CAMERA)


def free_tcp_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def has_vcan(name: str = "vcan0") -> bool:
    return os.path.exists(f"/sys/class/net/{name}")


@dataclass
class LabClient:
    """One client of the lab: its simulator's process (``None`` when the simulator lives in the client's
    process) and the client's process."""

    id: str
    device: str
    simulator: SimProcess | None
    process: subprocess.Popen | None = None
    log_path: str = ""
    more_simulators: list[SimProcess] = field(default_factory=list)  # its device's further nodes, in order

    @property
    def simulators(self) -> list[SimProcess]:
        """Every simulator process of the client, in its nodes' order (none: it shares the client's)."""
        return ([self.simulator] if self.simulator is not None else []) + self.more_simulators

    def set_anchor(self, anchor: float) -> None:
        """Make the simulator count its schedule from ``anchor`` (a ``time.monotonic()`` value)."""
        if self.simulator is not None:
            for sim in self.simulators:
                sim.set_anchor(anchor)
        else:  # the simulator runs in the client's process, started with its stdin a pipe
            assert self.process is not None and self.process.stdin is not None
            self.process.stdin.write(f"anchor {anchor!r}\n")
            self.process.stdin.flush()


@dataclass
class LocalLab:
    """Bring up with ``with LocalLab(folder) as lab:``; everything is torn down on exit.

    ``sources`` maps a client id to a signal source for its simulator (default:
    the built-in synthetic signals), or to a list of them, one simulator each, for a
    device of several nodes its client opens together; ``schedules`` to a send schedule (replay);
    ``client_options`` to driver options its client is given besides the simulator's
    (``--option KEY=VALUE``); ``sim_options`` to options its simulator is opened with
    (``open(**options)``, e.g. a camera's ``scene``, ``seed`` and ``size``).
    ``anchor_delay_s`` delays every simulator's first record by the same
    amount from one common instant, so replayed devices keep their recorded
    relative timing.
    """

    folder: str
    devices: tuple[str, ...] = DEVICES
    ids: dict[str, str] = field(default_factory=dict)  # client id -> device (default: id = device name)
    sources: dict[str, Any] = field(default_factory=dict)
    rates: dict[str, float] = field(default_factory=dict)
    schedules: dict[str, Any] = field(default_factory=dict)
    client_options: dict[str, dict[str, Any]] = field(default_factory=dict)  # client id -> extra driver options
    sim_options: dict[str, dict[str, Any]] = field(default_factory=dict)  # client id -> extra simulator options
    can_bus: str = "auto"  # the CAN devices' bus: auto | vcan | virtual
    connect_timeout_s: float = 60.0
    anchor_delay_s: float | None = None
    session: str | None = None  # coordinator session name (default: a new one named by the time)
    coordinator: Coordinator | None = None
    clients: dict[str, LabClient] = field(default_factory=dict)
    can_bus_used: str = ""  # vcan | virtual, once a CAN device is up
    endpoint: str = ""  # the coordinator's (default: a free loopback port); give one when a source must know it

    def __post_init__(self) -> None:
        self._lab_token = uuid.uuid4().hex[:8]
        if not self.ids:
            self.ids = {d: d for d in self.devices}
        self.folder = os.path.abspath(self.folder)

    # -- bring up / tear down ----------------------------------------------------------
    def __enter__(self) -> "LocalLab":
        try:
            self.up()
        except BaseException:
            self.down()
            raise
        return self

    def __exit__(self, *exc) -> None:
        self.down()

    def up(self) -> None:
        os.makedirs(self.logs_dir, exist_ok=True)
        self.endpoint = self.endpoint or f"tcp/127.0.0.1:{free_tcp_port()}"
        settings = ZenohSettings(listen=[self.endpoint])
        self.coordinator = Coordinator(os.path.join(self.folder, "coordinator"), settings, session=self.session).open()
        anchor = time.monotonic() + self.anchor_delay_s if self.anchor_delay_s is not None else None
        for cid, device in self.ids.items():
            self.clients[cid] = self._start_client(cid, device, anchor)
        if not self.coordinator.wait_for_clients(list(self.clients), timeout=self.connect_timeout_s):
            missing = [c for c in self.clients if c not in self.coordinator.registry.alive()]
            raise LabError(f"clients did not connect within {self.connect_timeout_s:.0f} s: {', '.join(missing)} "
                           f"(see their logs in {self.logs_dir}){self._exit_notes()}")

    def down(self) -> None:
        # The coordinator goes first, so that clients ending is not reported as clients lost.
        if self.coordinator is not None:
            self.coordinator.close()
            self.coordinator = None
        for c in self.clients.values():
            if c.process is not None and c.process.poll() is None:
                c.process.terminate()
        for c in self.clients.values():
            if c.process is not None:
                try:
                    c.process.wait(timeout=15)
                except subprocess.TimeoutExpired:
                    c.process.kill()
                    c.process.wait()
                if c.process.stdin is not None:
                    c.process.stdin.close()
            for sim in c.simulators:
                try:
                    sim.stop()
                except Exception as exc:  # a simulator that failed must not keep the rest up
                    log.warning("%s simulator: %s", c.id, exc)
        self.clients.clear()

    @property
    def coord(self) -> Coordinator:
        """The coordinator of the lab while it is up (inside its ``with``)."""
        if self.coordinator is None:
            raise LabError("the lab is not up: use it as `with LocalLab(...) as lab:`")
        return self.coordinator

    @property
    def logs_dir(self) -> str:
        return os.path.join(self.folder, "logs")

    def client_data(self, cid: str) -> str:
        return os.path.join(self.folder, "clients", cid)

    # -- clients -----------------------------------------------------------------------
    def _start_client(self, cid: str, device: str, anchor: float | None) -> LabClient:
        options: dict[str, Any] = dict(self.sim_options.get(cid, {}))
        if cid in self.sources:
            options["source"] = self.sources[cid]
        if cid in self.rates:
            options["rate_hz"] = self.rates[cid]
        if cid in self.schedules:
            options["schedule"] = self.schedules[cid]
        if simulator_class(device).has_serial_number:
            # every simulated unit has a serial number of its own, as real ones do: a driver of
            # another lab on this machine that reopens a recycled pty refuses this unit
            options.setdefault("serial", f"SIM-{self._lab_token}-{cid}")
        # Hosted by transport: a serial or camera simulator in a process of its own (a new pty; a
        # loopback address); a CAN one on vcan0, or on the per-process virtual bus together with
        # its client. Another kind of link (LSL) adds its case here.
        transport = simulator_transport(device)
        if transport is CAN:
            self.can_bus_used = self._can_bus()
            if self.can_bus_used == "virtual":
                return self._can_host_process(cid, device, options, anchor)
            options.update(interface="socketcan", channel="vcan0")
        elif transport not in OWN_PROCESS_TRANSPORTS:
            raise LabError(f"{cid}: the local lab has no way yet to host a simulator on a {transport.title} link")
        entry = LabClient(cid, device, None, log_path=os.path.join(self.logs_dir, f"{cid}.log"))
        try:
            for k, node_options in enumerate(_node_options(options)):
                sim = SimProcess(device, node_options, env={**os.environ, "PYTHONPATH": repo_pythonpath()},
                                 log_path=os.path.join(self.logs_dir, f"{cid}-simulator{f'-{k + 1}' if k else ''}.log"))
                if entry.simulator is None:
                    entry.simulator = sim
                else:
                    entry.more_simulators.append(sim)
                if anchor is not None:
                    sim.set_anchor(anchor)
            self._client_process(entry)
        except BaseException:
            for sim in entry.simulators:
                sim.stop()
            raise
        return entry

    def _can_bus(self) -> str:
        if self.can_bus == "auto":
            return "vcan" if has_vcan() else "virtual"
        if self.can_bus == "vcan" and not has_vcan():
            raise LabError("a vcan0 CAN bus was asked (--rubik vcan), but this kernel has no vcan0 interface")
        return self.can_bus

    def _client_argv(self, entry: LabClient) -> list[str]:
        argv = [sys.executable, "-m", "acq_console.main", "client", entry.device, "--id", entry.id,
                "--connect", self.endpoint, "--data", self.client_data(entry.id), "--exit-with-stdin"]
        assert entry.simulator is not None  # a client with a process of its own has a simulator process
        config = entry.simulator.driver_config
        if entry.more_simulators:  # one client opens every node's simulator
            joint = getattr(simulator_class(entry.device), "joint_config", None)
            if joint is None:
                raise LabError(f"{entry.id}: a {entry.device} client opens one simulator, not "
                               f"{len(entry.simulators)}")
            config = joint([s.driver_config for s in entry.simulators])
        argv += link_argv(config, simulator_transport(entry.device))
        for key, value in self.client_options.get(entry.id, {}).items():
            argv += ["--option", f"{key}={json.dumps(value)}"]
        return argv

    def _client_process(self, entry: LabClient) -> None:
        env = {**os.environ, "PYTHONPATH": repo_pythonpath()}
        with open(entry.log_path, "wb") as logf:
            # Its standard input is a pipe only this process holds: if the lab ends in any way
            # (even killed), the client sees it close and stops.
            entry.process = subprocess.Popen(self._client_argv(entry), stdout=logf, stderr=subprocess.STDOUT,
                                             stdin=subprocess.PIPE, env=env)

    def can_host_argv(self, cid: str, device: str, options: dict[str, Any]) -> list[str]:
        """The command of a CAN device's simulator and client in one process (:mod:`replay.can_host`)."""
        from .recorded import RecordedSource

        argv = [sys.executable, "-m", "replay.can_host", device, "--connect", self.endpoint, "--id", cid,
                "--data", self.client_data(cid)]
        source = options.get("source")
        if isinstance(source, RecordedSource):
            argv += ["--replay", source.recording.path, "--speed", repr(source.speed)]
        elif source is not None:
            raise LabError(f"on the virtual bus the {device} simulator can be driven only by the built-in "
                           "signals or a recording")
        if "rate_hz" in options:
            argv += ["--rate", repr(options["rate_hz"])]
        return argv

    def _can_host_process(self, cid: str, device: str, options: dict[str, Any], anchor: float | None) -> LabClient:
        """A CAN device's simulator and client together in one process (the virtual bus is per process)."""
        argv = self.can_host_argv(cid, device, options)
        entry = LabClient(cid, device, None, log_path=os.path.join(self.logs_dir, f"{cid}.log"))
        env = {**os.environ, "PYTHONPATH": repo_pythonpath()}
        with open(entry.log_path, "wb") as logf:
            entry.process = subprocess.Popen(argv, stdout=logf, stderr=subprocess.STDOUT, stdin=subprocess.PIPE,
                                             env=env, text=True)
        if anchor is not None:
            entry.set_anchor(anchor)
        return entry

    def _exit_notes(self) -> str:
        notes = []
        for c in self.clients.values():
            if c.process is not None and c.process.poll() is not None:
                tail = Path(c.log_path).read_text(errors="replace").strip().splitlines()[-3:]
                notes.append(f"\n  {c.id} exited with {c.process.returncode}: " + " | ".join(tail))
        return "".join(notes)

    # -- running -----------------------------------------------------------------------
    def record(self, seconds: float, *, name: str = "", start_in_s: float = 1.0, on_tick=None,
               stop: threading.Event | None = None, until=None, on_started=None, stop_at=None) -> dict[str, Any]:
        """Record one run of ``seconds`` with a scheduled start; ``stop`` ends it early.

        With ``until`` (a callable), the run ends as soon as ``until()`` is true,
        and ``seconds`` is only the longest it may last: 0.3 s later, or at ``stop_at()``
        (an instant on the coordinator's clock, which may have passed: the clients keep
        what is stamped before it and was still in flight). ``on_started(at_ns)`` is
        called once the start instant (coordinator clock) is scheduled.
        """
        coord = self.coord
        started = coord.run_start(name=name, at_s=start_in_s)
        if on_started is not None:
            on_started(started["at_ns"])
        failed = {c: r.get("error", "") for c, r in started["clients"].items() if not r.get("ok")}
        if failed:
            log.warning("run %s: clients that did not start: %s", started["run"], failed)
        end_ns = started["at_ns"] + int(seconds * 1e9)
        stop = stop or threading.Event()
        while not stop.is_set():
            left = (end_ns - coord.clock()) / 1e9
            if left <= 0.3:  # close enough: schedule the stop at the exact end
                break
            if until is not None and until():
                end_ns = stop_at() if stop_at is not None else coord.clock() + int(0.3e9)
                break
            stop.wait(min(UNTIL_POLL_S if until is not None else 1.0, left - 0.3))
            if on_tick is not None:
                on_tick(started["run"], max(0.0, (coord.clock() - started["at_ns"]) / 1e9), seconds, coord.status())
        at_s = (end_ns - coord.clock()) / 1e9 if not stop.is_set() else 0.0
        if stop_at is None:
            at_s = max(0.0, at_s)
        stopped = coord.run_stop(at_s=at_s)
        return {"start": started, "stop": stopped}

    def collect(self) -> dict[str, Any]:
        return self.coord.collect()

    def control(self, msg: dict[str, Any], clients: list[str] | None = None) -> None:
        """Send ``msg`` to the signal source of every (or the given) client's simulator (``source.control``)."""
        for cid in clients or list(self.clients):
            sims = self.clients[cid].simulators
            if not sims:
                raise LabError(f"{cid}: its simulator shares the client's process and takes no control messages")
            for sim in sims:
                sim.control(msg)

    @property
    def session_dir(self) -> str:
        return os.path.join(self.coord.data_dir, self.coord.session.name)


def _node_options(options: dict[str, Any]) -> list[dict[str, Any]]:
    """The options of each simulator of a client: one, or one per source of a list (its nodes), each
    node with a serial number of its own (the first keeps the client's)."""
    sources = options.get("source")
    if not isinstance(sources, (list, tuple)):
        return [options]
    if not sources:
        raise LabError("a client given a list of sources needs at least one")
    out = []
    for k, source in enumerate(sources):
        node = {**options, "source": source}
        if k and "serial" in node:
            node["serial"] = f"{node['serial']}-{k + 1}"
        out.append(node)
    return out


def repo_pythonpath() -> str:
    """PYTHONPATH for this checkout's programs started as child processes."""
    here = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
    extra = os.environ.get("PYTHONPATH", "")
    return here + (os.pathsep + extra if extra else "")
