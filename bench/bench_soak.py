"""Soak: the five-device local lab (as ``handle demo`` builds it) recording run after run for
``--minutes`` (default 30) while faults come at random times: a client's network link cut
(silent, longer than the lease), a coordinator restart, a device unplugged and plugged back
in (its simulator's port closed and reopened), and garbage bytes on serial links.

Printed: every run's every client (samples stored, expected by rate x duration, verdict and
reasons), whether each sample is accounted for (stored, or named in the verdict), every run
ended on every client (no client recording, no stop still owed, every file closed with its
footer), the manifest's counts against the files', and each client process's RSS, sampled every
``RSS_EVERY_S`` from a warmed-up start (after a first run that has each fault once, so that a
code path's first use is not read as growth): its growth over the first and the second half of the
soak (warm-up settles, a leak goes on at its rate), for the whole RSS and for its two parts,
anonymous memory and mapped files (a library's pages, mapped once when a code path first runs,
are no leak). Exit code 1 if something is unaccounted for
or a run did not end.

    python -m bench.bench_soak [--minutes 30] [--run-seconds 60] [--seed 1] [--keep DIR] [--no-warm-up]
"""

from __future__ import annotations

import argparse
import json
import os
import random
import shutil
import socket
import sys
import tempfile
import threading
import time
from typing import Any

from acq_common.errors import HandleError
from acq_common.zenoh_config import ZenohSettings
from acq_server.coordinator import Coordinator
from replay.lab import LabClient, LocalLab, repo_pythonpath
from replay.sim_host import SimProcess

SESSION = "soak"
CUT_CLIENT = "cyberglove"  # its link to the coordinator goes through a relay that can be cut
UNPLUG_CLIENT = "polhemus"  # its port is a symbolic link to whichever simulator is plugged in
GARBAGE_CLIENTS = ("cyberglove", "polhemus", "sensing_can", "tekscan")
CUT_S = 15.0  # beyond Zenoh's 10 s lease: the coordinator declares the client lost
DOWN_S = 5.0  # the coordinator is down this long
AWAY_S = 3.0  # the device is unplugged this long


class CuttableLink:
    """A TCP relay in front of the coordinator whose cable can be pulled: while cut it forwards
    nothing and closes nothing (a silent link, as a cable pulled further along); once mended
    what the kernel buffered meanwhile flows on."""

    def __init__(self, target: tuple[str, int]) -> None:
        self.target = target
        self._up = threading.Event()
        self._up.set()
        self._server = socket.create_server(("127.0.0.1", 0))
        self.port = self._server.getsockname()[1]
        self._socks: list[socket.socket] = []
        threading.Thread(target=self._accept, name="relay-accept", daemon=True).start()

    def cut(self) -> None:
        self._up.clear()

    def mend(self) -> None:
        self._up.set()

    def close(self) -> None:
        self._up.set()
        for s in [self._server, *self._socks]:
            try:
                s.close()
            except OSError:
                pass

    def _accept(self) -> None:
        while True:
            try:
                conn, _ = self._server.accept()
                peer = socket.create_connection(self.target)
            except OSError:
                if self._server.fileno() < 0:
                    return
                continue
            self._socks += [conn, peer]
            for a, b in ((conn, peer), (peer, conn)):
                threading.Thread(target=self._pump, args=(a, b), daemon=True).start()

    def _pump(self, src: socket.socket, dst: socket.socket) -> None:
        try:
            while data := src.recv(65536):
                self._up.wait()
                dst.sendall(data)
        except OSError:
            pass
        for s in (src, dst):
            try:
                s.shutdown(socket.SHUT_RDWR)
            except OSError:
                pass


class SoakLab(LocalLab):
    """The local lab with a cuttable link for one client and an unpluggable port for another."""

    relay: CuttableLink | None = None

    def up(self) -> None:
        self.endpoint = self.endpoint or f"tcp/127.0.0.1:{_free_port()}"
        host, port = self.endpoint.split("/", 1)[1].rsplit(":", 1)
        self.relay = CuttableLink((host, int(port)))
        super().up()

    def down(self) -> None:
        super().down()
        if self.relay is not None:
            self.relay.close()

    def _port_link(self, cid: str) -> str:
        return os.path.join(self.folder, f"tty-{cid}")

    def _client_argv(self, entry: LabClient) -> list[str]:
        argv = super()._client_argv(entry)
        if entry.id == CUT_CLIENT:
            argv[argv.index("--connect") + 1] = f"tcp/127.0.0.1:{self.relay.port}"
        if entry.id == UNPLUG_CLIENT:
            link = self._port_link(entry.id)
            _point(link, entry.simulator.driver_config["port"])
            argv[argv.index("--port") + 1] = link
        return argv

    def unplug(self, cid: str, away_s: float) -> None:
        """Close the device's simulator (its pty goes away), then plug the same unit back in."""
        entry = self.clients[cid]
        os.remove(self._port_link(cid))
        entry.simulator.stop()
        time.sleep(away_s)
        entry.simulator = SimProcess(entry.device, {"serial": f"SIM-{self._lab_token}-{cid}"},
                                     log_path=os.path.join(self.logs_dir, f"{cid}-simulator.log"),
                                     env={**os.environ, "PYTHONPATH": repo_pythonpath()})
        _point(self._port_link(cid), entry.simulator.driver_config["port"])

    def restart_coordinator(self, down_s: float) -> None:
        data_dir = self.coordinator.data_dir
        self.coordinator.close()
        time.sleep(down_s)
        self.coordinator = Coordinator(data_dir, ZenohSettings(listen=[self.endpoint]), session=SESSION).open()


def _point(link: str, target: str) -> None:
    tmp = link + ".new"
    os.symlink(target, tmp)
    os.replace(tmp, link)


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


RSS_EVERY_S = 60.0


MEMORY_FIELDS = ("VmRSS", "RssAnon", "RssFile")  # /proc/PID/status: all of it, its own memory, mapped files


def memory_kib(pid: int) -> dict[str, int]:
    """The process's RSS and its two parts (KiB): anonymous memory (what it allocated) and mapped
    files (the pages of its libraries that code paths have touched: a path first run, such as
    a reconnect after the coordinator's restart, maps its pages once). Empty once it has gone."""
    out: dict[str, int] = {}
    try:
        with open(f"/proc/{pid}/status") as f:
            for line in f:
                key, _, value = line.partition(":")
                if key in MEMORY_FIELDS:
                    out[key] = int(value.split()[0])
    except OSError:
        return {}
    return out


def sample_rss(pids: dict[str, int], first_s: float, done: threading.Event) -> list[dict[str, dict[str, int]]]:
    """Each client's RSS (KiB) at ``first_s`` and every ``RSS_EVERY_S`` after until ``done``
    (the list fills while the soak runs)."""
    samples: list[dict[str, dict[str, int]]] = []

    def loop() -> None:
        wait = first_s
        while not done.wait(wait):
            samples.append({c: memory_kib(p) for c, p in pids.items()})
            wait = RSS_EVERY_S

    threading.Thread(target=loop, daemon=True).start()
    return samples


class Soak:
    """The run loop and the fault schedule over one :class:`SoakLab`."""

    def __init__(self, lab: SoakLab, minutes: float, run_s: float, seed: int) -> None:
        self.lab = lab
        self.total_s = minutes * 60
        self.run_s = run_s
        self.rng = random.Random(seed)
        self.lock = threading.RLock()  # a restart and a run's start or stop are never at once
        self.t0 = time.monotonic()
        self.log: list[str] = []
        self.done = threading.Event()

    def say(self, text: str) -> None:
        line = f"{time.monotonic() - self.t0:7.1f} s  {text}"
        self.log.append(line)
        print(line, flush=True)

    def schedule(self) -> list[tuple[float, str]]:
        span = (10.0, max(20.0, self.total_s - 40.0))
        events = [(self.rng.uniform(*span), "cut"), (self.rng.uniform(*span), "restart"),
                  (self.rng.uniform(*span), "unplug")]
        events += [(self.rng.uniform(5.0, self.total_s - 10.0), "garbage") for _ in range(max(3, int(self.total_s / 60)))]
        return sorted(events)

    def faults(self, events: list[tuple[float, str]]) -> None:
        for at, what in events:
            if self.done.wait(max(0.0, at - (time.monotonic() - self.t0))):
                return
            try:
                getattr(self, f"_{what}")()
            except Exception as exc:  # a fault that could not be made is reported, the soak goes on
                self.say(f"{what} FAILED: {type(exc).__name__}: {exc}")

    def _cut(self) -> None:
        self.say(f"link of {CUT_CLIENT} cut for {CUT_S:g} s")
        self.lab.relay.cut()
        threading.Timer(CUT_S, self._mend).start()

    def _mend(self) -> None:
        self.lab.relay.mend()
        self.say(f"link of {CUT_CLIENT} mended")

    def _restart(self) -> None:
        with self.lock:
            self.say(f"coordinator restarted (down {DOWN_S:g} s)")
            self.lab.restart_coordinator(DOWN_S)
            self.say("coordinator back")

    def _unplug(self) -> None:
        self.say(f"{UNPLUG_CLIENT} unplugged for {AWAY_S:g} s")
        self.lab.unplug(UNPLUG_CLIENT, AWAY_S)
        self.say(f"{UNPLUG_CLIENT} plugged back in")

    def _garbage(self, cid: str | None = None) -> None:
        cid = cid or self.rng.choice(GARBAGE_CLIENTS)
        data = bytes(self.rng.getrandbits(8) for _ in range(200)) + b"\r\n" * 4 + b"\n" * 4
        self.lab.clients[cid].simulator.inject(data)
        self.say(f"{len(data)} garbage bytes injected on {cid}'s link")

    def warm_up(self) -> None:
        """One run with every fault once, before the measured soak (whose clock starts after it):
        a code path run for the first time (a reconnect, a device's return, a parse error)
        maps its library pages and fills its caches once, which the soak's first and second
        halves would otherwise read as growth. The run is in the session and accounted for
        like the others."""
        self.say("warm-up: one run with each fault once")
        with self.lock:
            self._retry(lambda: self.lab.coordinator.run_start(name="warm-up", at_s=0.5))
        for cid in GARBAGE_CLIENTS:
            self._garbage(cid)
        self.say(f"link of {CUT_CLIENT} cut for {CUT_S:g} s")
        self.lab.relay.cut()
        time.sleep(CUT_S)  # the fault's own length
        self._mend()
        self._wait_back([CUT_CLIENT])
        self._unplug()
        self._restart()
        self._wait_back(list(self.lab.clients))
        with self.lock:
            stopped = self._retry(lambda: self.lab.coordinator.run_stop(at_s=0.5))
        self.say(f"warm-up run {stopped['run']} stopped: {stopped['coverage']}")
        settle(self.lab, 60.0)
        self.t0 = time.monotonic()
        self.say("the measured soak starts")

    def _wait_back(self, ids: list[str], timeout: float = 60.0) -> None:
        if not self.lab.coordinator.wait_for_clients(ids, timeout=timeout):
            self.say(f"warm-up: not every one of {', '.join(ids)} back within {timeout:g} s")

    def runs(self) -> None:
        k = 0
        while time.monotonic() - self.t0 < self.total_s - self.run_s / 2:
            k += 1
            with self.lock:
                started = self._retry(lambda: self.lab.coordinator.run_start(name=f"soak-{k}", at_s=0.5))
            self.say(f"run {started['run']} started on {sum(1 for r in started['clients'].values() if r.get('ok'))}"
                     f"/{len(started['clients'])} clients")
            time.sleep(min(self.run_s, max(1.0, self.total_s - (time.monotonic() - self.t0))))
            with self.lock:
                stopped = self._retry(lambda: self.lab.coordinator.run_stop(at_s=0.5))
            self.say(f"run {stopped['run']} stopped: {stopped['coverage']}")
            time.sleep(2.0)

    def _retry(self, op):
        for attempt in range(10):
            try:
                return op()
            except HandleError as exc:
                self.say(f"  (retrying: {exc})")
                time.sleep(2.0)
        return op()


def settle(lab: SoakLab, timeout: float) -> None:
    """Until no client records and no stop is owed (the cut client's may still be on its way)."""
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        st = lab.coordinator.status()
        runs = lab.coordinator.session.runs
        busy = [c for c, e in st["clients"].items() if (e.get("status") or {}).get("run")]
        owed = [c for r in runs for c, e in r["clients"].items() if "owed" in e]
        if not busy and not owed and st["run"] is None:
            return
        time.sleep(1.0)


def account(lab: SoakLab) -> dict[str, Any]:
    """Every run of the session, client by client: stored (files and manifest agree), expected,
    verdict; a sample unaccounted for is one the files hold differently from the record, or a
    shortfall under a verdict that says complete."""
    from importers import load

    out: dict[str, Any] = {"runs": 0, "ended": True, "unaccounted": 0, "stored": 0, "expected": 0, "rows": []}
    session = os.path.join(lab.coordinator.data_dir, SESSION)
    manifest = json.load(open(os.path.join(session, "session.json")))
    for run in manifest["runs"]:
        out["runs"] += 1
        dur = ((run.get("scheduled_stop_ns") or 0) - (run.get("scheduled_start_ns") or 0)) / 1e9
        out["ended"] &= run["state"] in ("stopped", "failed")
        for cid, e in run["clients"].items():
            out["ended"] &= "owed" not in e
            cov = e.get("coverage") or {}
            row = {"run": run["number"], "client": cid, "verdict": cov.get("verdict", "?"),
                   "reasons": "; ".join(cov.get("reasons", []) + [f"{s}: {', '.join(v['reasons'])}" for s, v in
                                                                  (cov.get("streams") or {}).items() if v["reasons"]]),
                   "late": e.get("stop_delivered", {}).get("late_ns"), "stored": 0, "expected": 0, "files": "ok"}
            for f in e.get("files", []):
                path = os.path.join(lab.client_data(cid), SESSION, f)
                try:
                    rec = load(path, strict=False)
                except Exception as exc:
                    row["files"] = f"{f}: {exc}"
                    out["unaccounted"] += 1
                    continue
                if rec.footer is None:
                    row["files"] = f"{f}: no footer"
                    out["ended"] = False
                for name, c in (e.get("counts") or {}).items():
                    held = len(rec.streams[name]) if name in rec.streams else 0
                    if held != c["count"] and not e.get("file_counts"):
                        row["files"] = f"{f} {name}: holds {held}, the record says {c['count']}"
                        out["unaccounted"] += abs(held - c["count"])
            for name, c in (e.get("counts") or {}).items():
                rate = c.get("rate_hz")
                row["stored"] += c["count"]
                row["expected"] += round(rate * dur) if rate else c["count"]
            short = row["expected"] - row["stored"]
            if row["verdict"] == "complete" and abs(short) > 0.02 * row["expected"] + 2 * len(e.get("counts") or {}):
                out["unaccounted"] += abs(short)
            if row["verdict"] != "complete" and not row["reasons"]:
                out["unaccounted"] += abs(short)  # incomplete, but nothing named
            out["stored"] += row["stored"]
            out["expected"] += row["expected"]
            out["rows"].append(row)
    return out


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--minutes", type=float, default=30.0)
    ap.add_argument("--run-seconds", type=float, default=60.0)
    ap.add_argument("--seed", type=int, default=1)
    ap.add_argument("--keep", help="keep the lab's folder here (default: a temporary one, removed)")
    ap.add_argument("--no-warm-up", dest="warm_up", action="store_false",
                    help="start the measured soak at once, without a run that has each fault once first")
    args = ap.parse_args(argv)
    folder = args.keep or tempfile.mkdtemp(prefix="handle-soak-")
    try:
        lab = SoakLab(folder, session=SESSION)
        with lab:
            soak = Soak(lab, args.minutes, min(args.run_seconds, args.minutes * 60 / 2), args.seed)
            pids = {c: e.process.pid for c, e in lab.clients.items() if e.process is not None}
            if args.warm_up:
                soak.warm_up()
            events = soak.schedule()
            soak.say(f"{len(lab.clients)} clients ({', '.join(lab.clients)}), {args.minutes:g} min, runs of "
                     f"{soak.run_s:g} s; faults at " + ", ".join(f"{what} {at:.0f} s" for at, what in events))
            faults = threading.Thread(target=soak.faults, args=(events,), daemon=True)
            faults.start()
            rss = sample_rss(pids, min(20.0, soak.run_s / 2), soak.done)  # from a warmed-up recording on
            soak.runs()
            soak.done.set()
            faults.join(timeout=DOWN_S + AWAY_S + 30)
            settle(lab, 60.0)
            rss.append({c: memory_kib(p) for c, p in pids.items()})
            result = account(lab)
            alive = {c: e.process is not None and e.process.poll() is None for c, e in lab.clients.items()}
        _report(result, rss, alive)
        return 0 if result["unaccounted"] == 0 and result["ended"] and all(alive.values()) else 1
    finally:
        if not args.keep:
            shutil.rmtree(folder, ignore_errors=True)


def _report(result: dict[str, Any], rss: list[dict[str, dict[str, int]]], alive: dict) -> None:
    print("\nrun client        stored  expected verdict     late stop  reasons")
    for r in result["rows"]:
        late = f"{r['late'] / 1e9:7.1f} s" if r["late"] else "        -"
        files = "" if r["files"] == "ok" else f"  FILES: {r['files']}"
        print(f"{r['run']:>3} {r['client']:<12} {r['stored']:>7} {r['expected']:>9} {r['verdict']:<10} {late}  "
              f"{r['reasons'][:160]}{files}")
    print(f"\n{result['runs']} runs; samples stored {result['stored']}, expected by rate x duration "
          f"{result['expected']}; unaccounted for: {result['unaccounted']}")
    print(f"every run ended on every client (no recording, no stop owed, every footer written): {result['ended']}")
    print(f"client memory, {len(rss)} samples: RSS at the start, middle and end, and the growth over each half "
          "of the RSS, of its anonymous part and of its mapped files")
    for c in rss[0] if rss else {}:
        print(f"  {c:<12} {_halves(rss, c, 'VmRSS', ' -> ')}{'' if alive[c] else '  EXITED'}")
        print(f"  {'':<12} anonymous {_halves(rss, c, 'RssAnon', '')}   files {_halves(rss, c, 'RssFile', '')}")
        print(f"  {'':<12} anonymous above the start at each sample (KiB): {_series(rss, c, 'RssAnon')}")


def _series(rss: list[dict[str, dict[str, int]]], client: str, field: str) -> str:
    """One memory field of a client at each sample, as its growth since the first: a leak climbs
    at its rate to the end, warm-up levels off."""
    kib = [r.get(client, {}).get(field, 0) for r in rss]
    return " ".join(f"{k - kib[0]:+d}" for k in kib)


def _halves(rss: list[dict[str, dict[str, int]]], client: str, field: str, arrow: str) -> str:
    """One memory field of a client over the soak: start -> middle -> end (with ``arrow``), and
    the growth over each half."""
    kib = [r.get(client, {}).get(field, 0) for r in rss]
    start, mid, end = kib[0], kib[len(kib) // 2], kib[-1]
    levels = f"{start:>7} -> {mid:>7} -> {end:>7} KiB  " if arrow else ""
    return f"{levels}first half {mid - start:+d} KiB, second half {end - mid:+d} KiB"


if __name__ == "__main__":
    sys.exit(main())
