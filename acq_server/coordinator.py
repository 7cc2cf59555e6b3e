"""The coordinator: Zenoh router, client registry, sessions and runs, time reference, collection.

:class:`Coordinator` is the Python API behind ``handle server`` and the
operator commands::

    with Coordinator("data", ZenohSettings(listen=["tcp/127.0.0.1:7447"])) as coord:
        coord.wait_for_clients(["glove", "tracker"], timeout=10)
        coord.run_start(name="pour", at_s=0.5)
        ...
        coord.run_stop(at_s=0.5)
        coord.collect()

Run start and stop are scheduled on the coordinator clock a little ahead
(``at_s``); each client converts the instant with its measured offset, so all
files of a run begin and end together whatever the network latency.

A restarted coordinator learns from the clients' status which session and run
they are recording and adopts it, so that run can still be stopped.
"""

from __future__ import annotations

import json
import logging
import os
import queue
import secrets
import shutil
import tempfile
import threading
import time
from collections.abc import Callable
from concurrent.futures import ThreadPoolExecutor
from typing import Any

from acq_common.cli import clock_time
from acq_common import protocol as P
from acq_common.errors import ConfigError, CoordinatorError, HandleError
from acq_common.experiment import check_note_kind, check_run_meta
from acq_common.zenoh_config import ZenohSettings, exposure, loopback_port, open_session
from formats.coverage import COMPLETE, INCOMPLETE, client_reasons, judge_client

from . import experiment_record
from .access import INTERNAL_USER, Roles, acl_config
from .collect import collect_client
from .credentials import common_name, read_users
from .registry import Registry
from .session import Session

log = logging.getLogger("handle.coordinator")
ACTIVE = (P.PREPARED, P.RECORDING, P.STOPPING)
STATUS_RING = 4096  # statuses held for the registry's thread: 16 s of 256 clients
RECENT_RUNS = 20  # runs of the session in a status reply (the console lists them with their verdicts)


class Coordinator:
    """The lab's coordinator, and the router that clients and operator tools connect to.

    With a roles file the router and the coordinator are two Zenoh sessions in
    one process: the router listens and enforces the access control built
    from the roles file; the coordinator is a client session of it that logs
    in with its own credential (a generated password login, or the server's
    certificate with mutual TLS) on a loopback endpoint of its own. Zenoh's
    access control applies to remote sessions only, so this is what lets the
    router make sure that the coordinator, and nobody else, answers
    ``coord/time`` and ``coord/cmd`` and calls the clients. Without access
    control the coordinator serves from the router's own session (nothing to
    enforce, and one network hop less for every command and time probe).

    Listening beyond loopback without authentication and roles is refused
    unless ``insecure_open_network`` (see :func:`zenoh_config.exposure`).
    """

    def __init__(self, data_dir: str, settings: ZenohSettings | None = None, *, session: str | None = None,
                 command_timeout: float = 5.0, clock: Callable[[], int] = time.time_ns,
                 insecure_open_network: bool = False) -> None:
        self.data_dir = data_dir
        self.insecure_open_network = insecure_open_network
        # refused before anything is created: an unprotected router beyond loopback
        self.warning = exposure(settings or ZenohSettings(), insecure_open_network=insecure_open_network)
        self.router = None
        self._private: str | None = None
        self.settings = settings or ZenohSettings()
        self.keys = P.Keys(self.settings.prefix)
        self.clock = clock
        self.timeout = command_timeout
        self.session = Session.open(data_dir, session)
        self.registry = Registry(self.keys, on_status=self._on_status, on_presence=self._on_presence, clock=clock)
        self.z = None
        self._op_lock = threading.RLock()  # one operator action at a time
        self._doc_lock = threading.RLock()  # the manifest
        self._requests: queue.SimpleQueue = queue.SimpleQueue()
        self._entities: list[Any] = []
        self._worker: threading.Thread | None = None
        self._status_thread: threading.Thread | None = None
        # notes reach the clients from here, so that a note command is answered at once
        self._note_pool = ThreadPoolExecutor(max_workers=1, thread_name_prefix="coord-note")
        self._notes_pending: list[Any] = []

    # -- lifecycle ---------------------------------------------------------------------
    def open(self) -> "Coordinator":
        import zenoh

        if self.warning:
            log.warning("%s", self.warning)
        try:
            if self.settings.roles_file:
                self._private = tempfile.mkdtemp(prefix="handle-coordinator-")  # mode 0700: the generated login
                router_conf, own_conf, own_ep = self._configs()
                self.router = open_session(router_conf, "coordinator: cannot start the router")
                z = self.z = open_session(own_conf, "coordinator: cannot log in to its own router", [own_ep])
            else:  # no access control: the router's own session serves, one hop less (bench_coordinator --secure)
                z = self.z = self.router = open_session(self.settings.router_config(), "coordinator")
        except BaseException:
            self._close_sessions()
            raise
        # On a ring: a callback's queue (256, Zenoh's default) that filled while the coordinator was
        # busy stopped Zenoh reading the links the statuses came on, and with them every reply of
        # those clients (hundreds of clients, a status each a second). A status is the client's
        # whole state: when the registry's thread falls behind, the oldest are the ones to drop.
        status_sub = z.declare_subscriber(self.keys.status_any, zenoh.handlers.RingChannel(STATUS_RING))
        self._entities = [
            # The time service answers in Zenoh's own thread: it only decodes and stamps, never waits,
            # and a hand-over to a Python thread per probe delayed the replies (and so widened every
            # client's offset bound) when hundreds of clients probe.
            z.declare_queryable(self.keys.time, zenoh.handlers.Callback(self._on_time, indirect=False)),
            z.declare_queryable(self.keys.coord_cmd, self._on_command),
            z.declare_queryable(self.keys.coord_status, self._on_status_query),
            status_sub,
            z.liveliness().declare_subscriber(self.keys.clients_any, self.registry.on_liveliness, history=True),
        ]
        self._worker = threading.Thread(target=self._serve_requests, name="coord-cmd", daemon=True)
        self._worker.start()
        self._status_thread = threading.Thread(target=self._take_statuses, args=(status_sub,), name="coord-status",
                                               daemon=True)
        self._status_thread.start()
        log.info("coordinator up: session %s, listening on %s%s", self.session.name,
                 ", ".join(self.settings.listen or [P.DEFAULT_LISTEN]),
                 ", access control on" if self.settings.roles_file else "")
        return self

    def _configs(self):
        """The router's config (with access control), the coordinator session's, and its endpoint."""
        s = self.settings
        own_ep = f"{'tls' if s.tls_mtls else 'tcp'}/127.0.0.1:{loopback_port()}"
        own = ZenohSettings(connect=[own_ep], prefix=s.prefix, lease_ms=s.lease_ms)
        router = s.router_config()
        router.insert_json5("listen/endpoints", json.dumps([*(s.listen or [P.DEFAULT_LISTEN]), own_ep]))
        users, cns = [], []
        if s.tls_mtls:
            if not (s.tls_certificate and s.tls_private_key and s.tls_root_ca):
                raise ConfigError("mutual TLS needs the coordinator's certificate and key and the lab CA (--tls-ca)")
            own.tls_certificate, own.tls_private_key, own.tls_root_ca = s.tls_certificate, s.tls_private_key, s.tls_root_ca
            own.tls_mtls = True
            # its own loopback endpoint need not be a name in the certificate; the CA is still checked
            own.extra["transport/link/tls/verify_name_on_connect"] = False
            cns.append(common_name(s.tls_certificate))
        if s.dictionary_file:
            lines = read_users(s.dictionary_file)
            if INTERNAL_USER in lines:
                raise ConfigError(f"{s.dictionary_file}: the user {INTERNAL_USER} is reserved for the coordinator")
            own.user, own.password = INTERNAL_USER, secrets.token_urlsafe(24)
            path = os.path.join(self._private, "users.txt")
            fd = os.open(path, os.O_WRONLY | os.O_CREAT | os.O_EXCL, 0o600)
            with os.fdopen(fd, "w", encoding="utf-8") as f:
                f.write("".join(f"{u}:{p}\n" for u, p in {**lines, INTERNAL_USER: own.password}.items()))
            router.insert_json5("transport/auth/usrpwd/dictionary_file", json.dumps(path))
            users.append(INTERNAL_USER)
        if s.roles_file:
            acl = acl_config(Roles.load(s.roles_file), s.prefix, coordinator_users=users, coordinator_cns=cns)
            router.insert_json5("access_control", json.dumps(acl))
        return router, own.client_config(wait=False), own_ep

    def _close_sessions(self) -> None:
        for s in {id(x): x for x in (self.z, self.router) if x is not None}.values():
            s.close()
        self.z = self.router = None
        if self._private:
            shutil.rmtree(self._private, ignore_errors=True)
            self._private = None

    def close(self) -> None:
        if self.z is None:
            self._close_sessions()
            return
        self._requests.put(None)
        if self._worker is not None:
            self._worker.join(timeout=10)
        for e in self._entities:
            try:
                e.undeclare()
            except Exception:
                pass
        if self._status_thread is not None:
            self._status_thread.join(timeout=10)
        self._note_pool.shutdown(wait=True, cancel_futures=True)
        self._close_sessions()

    def __enter__(self) -> "Coordinator":
        return self.open()

    def __exit__(self, *exc) -> None:
        self.close()

    # -- time service and operator command queue ---------------------------------------
    def _on_time(self, query) -> None:
        t2 = self.clock()
        try:
            msg = P.decode(query.payload.to_bytes() if query.payload is not None else b"", ops=("time",))
            cid = msg.get("id")
            extra = {} if cid is None else {"known": self.registry.is_alive(P.check_name(cid, "client id"))}
        except P.ProtocolError as exc:
            query.reply_err(P.error(str(exc)))
            return
        query.reply(query.key_expr, P.encode({"ok": True, "t2": t2, **extra, "t3": self.clock()}))

    def _take_statuses(self, sub) -> None:
        """The clients' statuses, from the subscriber's ring, until it is undeclared."""
        for sample in sub:
            try:
                self.registry.on_status(sample)
            except Exception:  # one bad status must not end the registry's updates
                log.exception("status on %s not taken", sample.key_expr)

    def _on_status_query(self, query) -> None:
        # read-only: the viewer role may ask this, not coord/cmd
        P.serve(query, lambda msg: P.ok(**self.status()), ("status",), log)

    def _on_command(self, query) -> None:
        # status and notes answer at once (even during a long collect); the rest waits its turn
        try:
            op = P.decode(query.payload.to_bytes() if query.payload is not None else b"").get("op")
        except P.ProtocolError:
            op = None
        if op in ("status", "note"):
            P.serve(query, self._operator, P.COORD_OPS, log)
        else:
            self._requests.put(query)

    def _serve_requests(self) -> None:
        # Operator commands call clients and wait; they run here, not in Zenoh's callback threads.
        while True:
            q = self._requests.get()
            if q is None:
                return
            with q:
                P.serve(q, self._operator, P.COORD_OPS, log)

    def _operator(self, msg: dict[str, Any]) -> bytes:
        op = msg["op"]
        if op == "status":
            return P.ok(**self.status())
        if op == "run_start":
            name = msg.get("name") or ""
            at_s = _seconds(msg.get("at_s", 0.5))
            clients = msg.get("clients")
            if clients is not None:
                if not isinstance(clients, list) or len(clients) > 1000:
                    raise P.ProtocolError("clients must be a list of client ids")
                clients = [P.check_name(c, "client id") for c in clients]
            return P.ok(**self.run_start(name=name, at_s=at_s, clients=clients, meta=check_run_meta(msg.get("meta"))))
        if op == "run_stop":
            return P.ok(**self.run_stop(at_s=_seconds(msg.get("at_s", 0.5))))
        if op == "note":
            return P.ok(**self.note(P.check_text(msg.get("text"), "note"), kind=check_note_kind(msg.get("kind")),
                                    wait=False))
        if op == "experiment":
            return P.ok(**self.experiment(msg))
        res = self.collect()
        res.pop("folder", None)  # the server's absolute paths stay off the network (docs/security.md)
        return P.ok(**res)

    # -- registry events ------------------------------------------------------------------
    def _on_status(self, cid: str, status: dict[str, Any]) -> None:
        with self._doc_lock:
            changed = self.session.see_client(cid, status)
            run = status.get("run")
            if run is not None and status.get("state") in ACTIVE:
                changed |= self._adopt(cid, run)
            if changed:
                self._save()

    def _on_presence(self, cid: str, alive: bool) -> None:
        """Connections and losses of a run's clients go into the run's record."""
        with self._doc_lock:
            run = self.session.current_run()
            if run is None or cid not in run["clients"]:
                return
            run["clients"][cid].setdefault("events", []).append(
                {"t_ns": self.clock(), "event": "connected" if alive else "lost"})
            self._save()

    def _adopt(self, cid: str, run: dict[str, Any]) -> bool:
        """A client records a run this coordinator did not start (it was restarted): take it over."""
        sess, number = run["session"], run["run"]
        if sess != self.session.name:
            if self.session.runs or self._busy():
                return False
            log.warning("adopting session %s from client %s", sess, cid)
            self.session = Session.open(self.data_dir, sess)
        if not self.session.has_run(number):
            if self.session.current_run() is not None:
                return False
            log.warning("adopting run %d of session %s from client %s", number, sess, cid)
            r = self.session.new_run(number, run.get("name", ""))
            r["state"] = "running"
            r["adopted"] = True
            r["scheduled_start_ns"] = run.get("start_ns")
        r = self.session.run(number)
        if r["state"] not in ("prepared", "running"):
            return False
        if cid in r["clients"]:
            return False
        r["clients"][cid] = {"prepared": True, "adopted": True}
        return True

    def _busy(self) -> bool:
        return self.session.current_run() is not None

    def _save(self) -> None:
        try:
            self.session.save()
        except HandleError as exc:
            log.error("%s", exc)

    # -- operator API ---------------------------------------------------------------------
    def wait_for_clients(self, ids: list[str], timeout: float = 10.0, *, with_status: bool = True) -> bool:
        """Block until every client in ``ids`` is connected (and has sent a status)."""
        def ready(clients):
            return all(c in clients and clients[c].alive and (clients[c].status or not with_status) for c in ids)
        return self.registry.wait(ready, timeout)

    def status(self) -> dict[str, Any]:
        """Session, current run and every client's state (with the run's coverage so far)."""
        with self._doc_lock:
            run = self.session.current_run()
            clients = self.registry.snapshot()
            if run is not None and run.get("scheduled_start_ns"):
                for cid, e in clients.items():
                    if cid in run["clients"]:
                        e["coverage"] = self._live_coverage(run, e)
            # no server paths: the status goes to every operator and viewer
            return {"session": self.session.name, "t_ns": self.clock(),
                    "run": run, "runs": len(self.session.runs),
                    "recent_runs": [r for r in self.session.runs[-RECENT_RUNS:] if r is not run],
                    "clients": clients}

    def _coverage(self, run: dict[str, Any], entry: dict[str, Any], last: dict | None) -> dict[str, Any]:
        """A client's verdict on a stopped run (see formats.coverage)."""
        start, stop = run.get("scheduled_start_ns"), run.get("scheduled_stop_ns")
        if last is None:
            return {"verdict": INCOMPLETE, "reasons": [entry.get("error") or "files not reported closed"], "streams": {}}
        off = (entry.get("clock") or {}).get("offset_ns") or 0
        return judge_client(start_ns=start, stop_ns=stop, offset_ns=off, streams=last.get("counts") or {},
                            dropped=last.get("dropped", 0), closed=last.get("closed", ""), reason=last.get("reason", ""),
                            outages=last.get("outages"), error=entry.get("error", ""),
                            stop_late_ns=last.get("stop_late_ns", 0), parse_errors=last.get("parse_errors", 0),
                            rejected=last.get("rejected"))

    def _live_coverage(self, run: dict[str, Any], e: dict[str, Any]) -> dict[str, Any]:
        """The verdict so far of a client recording the current run: up to its latest status."""
        st = e.get("status") or {}
        rec = st.get("run")
        if not e.get("alive"):
            return {"verdict": INCOMPLETE, "reasons": ["client lost"], "streams": {}}
        if not rec or rec.get("run") != run["number"]:
            return {"verdict": INCOMPLETE, "reasons": ["not recording this run"], "streams": {}}
        off = (st.get("clock") or {}).get("offset_ns") or 0
        start = run["scheduled_start_ns"]
        upto = st.get("t_ns", 0) + off - LIVE_LAG_NS  # samples younger than this may still be on their way
        if upto <= start:
            return {"verdict": COMPLETE, "reasons": [], "streams": {}}
        cov = judge_client(start_ns=start, stop_ns=upto, offset_ns=off, streams=rec.get("counts") or {},
                           dropped=rec.get("dropped", 0), closed="clean", outages=rec.get("outages"), error="",
                           parse_errors=rec.get("parse_errors", 0), rejected=rec.get("rejected"))
        if st.get("device_state") == "lost":
            cov["verdict"] = INCOMPLETE
            cov["reasons"].append("device lost (reconnecting)")
        return cov

    def run_start(self, name: str = "", at_s: float = 0.5, clients: list[str] | None = None,
                  meta: dict[str, Any] | None = None) -> dict[str, Any]:
        """Prepare every (or the given) connected client, then start them all at now + ``at_s``.

        ``meta`` is the run's experiment metadata (task, condition, participant,
        repetition, protocol: :func:`acq_common.experiment.check_run_meta`): it goes
        into the run's record and into every client's files.
        """
        if name:
            P.check_name(name, "run name")
        meta = check_run_meta(meta)
        with self._op_lock:
            with self._doc_lock:
                cur = self.session.current_run()
                if cur is not None:
                    raise CoordinatorError(f"run {cur['number']} is still {cur['state']}; stop it first")
                ids = self._targets(clients)
                number = self.session.next_number()
                run = self.session.new_run(number, name)
                if meta:
                    run["experiment"] = meta
                self._save()
            extra = {"meta": meta} if meta else {}
            prep = self._fan_out(ids, "prepare", session=self.session.name, run=number, name=name, **extra)
            ready = [c for c in ids if prep[c]["ok"]]
            at_ns = self.clock() + int(at_s * 1e9)
            started = self._fan_out(ready, "start", session=self.session.name, run=number, at_ns=at_ns) if ready else {}
            results = {c: _start_result(prep[c], started.get(c)) for c in ids}
            with self._doc_lock:
                for c in ids:
                    res = results[c]
                    run["clients"][c] = {"prepared": prep[c]["ok"], "started": c in started and started[c]["ok"],
                                         "error": res.get("error", ""),
                                         **{k: res[k] for k in ("late_ns", "streaming") if k in res}}
                ok_ids = [c for c in ready if started[c]["ok"]]
                run["state"] = "running" if ok_ids else "failed"
                run["scheduled_start_ns"] = at_ns if ok_ids else None
                self._save()
            unstarted = [c for c in ready if c not in ok_ids]
            if unstarted:  # prepared but not started: don't leave their files open
                self._fan_out(unstarted, "abort", reason="run failed to start on this client",
                              session=self.session.name, run=number)
            silent = [c for c in ids if prep[c].get("silent")]
            if silent:  # a prepare that came too late must not leave its files open either
                self._note_pool.submit(self._fan_out, silent, "abort", session=self.session.name, run=number,
                                       reason="the prepare was not answered in time")
            log.info("run %d %s: start at %s on %s", number, name, clock_time(at_ns), ", ".join(ok_ids) or "no client")
            return {"session": self.session.name, "run": number, "name": name, "state": run["state"],
                    "at_ns": at_ns, "clients": results}

    def run_stop(self, at_s: float = 0.5, timeout: float | None = None) -> dict[str, Any]:
        """Stop the current run at now + ``at_s`` on every client; wait for their files to close."""
        with self._op_lock:
            self._flush_notes()
            with self._doc_lock:
                run = self.session.current_run()
                if run is None:
                    raise CoordinatorError(f"no run is in progress in session {self.session.name}{self._foreign_runs()}")
                number, sess = run["number"], self.session.name
                ids = sorted(set(run["clients"]) | set(self._recording(sess, number)))
            at_ns = self.clock() + int(at_s * 1e9)
            alive = set(self.registry.alive())
            res = self._fan_out([c for c in ids if c in alive], "stop", session=sess, run=number, at_ns=at_ns)
            res.update({c: {"ok": False, "error": _lost_text(self.registry.get(c))} for c in ids if c not in alive})
            wait = at_s + 5.0 if timeout is None else timeout
            closed = self._wait_closed([c for c in ids if res[c]["ok"]], sess, number, wait)
            with self._doc_lock:
                run["scheduled_stop_ns"] = at_ns
                for c in ids:
                    entry = run["clients"].setdefault(c, {})
                    entry.update(self._client_result(c, res[c], closed.get(c)))
                    entry["coverage"] = self._coverage(run, entry, closed.get(c))
                self._actual_times(run)
                run["state"] = "stopped"
                run["coverage"] = INCOMPLETE if any(run["clients"][c]["coverage"]["verdict"] != COMPLETE
                                                    for c in ids) or not ids else COMPLETE
                self._save()
            for c in ids:
                cov = run["clients"][c]["coverage"]
                if cov["verdict"] != COMPLETE:
                    log.warning("run %d: %s incomplete: %s", number, c, client_reasons(cov))
            log.info("run %d stopped at %s (%s)", number, clock_time(at_ns), run["coverage"])
            return {"session": sess, "run": number, "at_ns": at_ns, "coverage": run["coverage"],
                    "clients": {c: run["clients"][c] for c in ids}}

    def note(self, text: str, kind: str = "note", *, wait: bool = True) -> dict[str, Any]:
        """Annotate the current run, stamped now on this clock; with no run in progress it is
        refused (a note meant for a run must not land silently on the previous one).

        ``kind`` is ``"note"`` (free text) or ``"marker"`` (a label, e.g. from the
        protocol's marker dictionary). During a run the note also goes to every
        client of the run, which writes it into both its files at this instant
        converted to its own clock; the manifest's note then says, per client,
        ``delivered: "ok"`` or why not. ``wait=False`` returns before the clients
        have it (the operator command does; a run stop waits for it).
        """
        P.check_text(text, "note")
        kind = check_note_kind(kind)
        t_ns = self.clock()
        with self._doc_lock:
            run = current = self.session.current_run()
            if run is None:
                last = f" (the last was run {self.session.runs[-1]['number']}, stopped)" if self.session.runs else ""
                raise CoordinatorError(f"no run in progress{last}: a note annotates the current run; "
                                       "start one with 'handle run start'")
            entry = self.session.note(text, run)
            entry.update(t_ns=t_ns, kind=kind)
            self._save()
        if current is not None:
            ids = [c for c, e in current["clients"].items() if e.get("prepared")]
            job = self._note_pool.submit(self._deliver_note, current, entry, ids)
            with self._doc_lock:
                self._notes_pending = [f for f in self._notes_pending if not f.done()] + [job]
            if wait:
                job.result()
        return {"session": self.session.name, "run": run["number"] if run else None, **entry}

    def _deliver_note(self, run: dict[str, Any], entry: dict[str, Any], ids: list[str]) -> None:
        alive = set(self.registry.alive())
        res = self._fan_out([c for c in ids if c in alive], "note", session=self.session.name, run=run["number"],
                            t_ns=entry["t_ns"], kind=entry["kind"], text=entry["text"])
        with self._doc_lock:
            entry["delivered"] = {c: "ok" if c in res and res[c]["ok"] else
                                  (res[c].get("error", "") if c in res else "client not connected") for c in sorted(ids)}
            self._save()

    def _flush_notes(self, timeout: float = 10.0) -> None:
        """Wait until the notes sent so far have reached the clients (before their files close)."""
        with self._doc_lock:
            jobs, self._notes_pending = self._notes_pending, []
        for job in jobs:
            try:
                job.result(timeout=timeout)
            except Exception as exc:  # a note that could not be delivered is in the manifest already
                log.warning("note not delivered: %s", exc)

    def marker(self, label: str) -> dict[str, Any]:
        """A marker (a short label) on the current run, stamped now."""
        return self.note(P.check_name(label, "marker"), kind="marker")

    def experiment(self, msg: dict[str, Any]) -> dict[str, Any]:
        """Record the session's protocol, a run's outcome or a skipped planned run (``experiment_record``)."""
        with self._doc_lock:
            entry = experiment_record.apply(self.session, msg, self.clock())
            self._save()
        return {"session": self.session.name, **entry}

    def collect(self, clients: list[str] | None = None, timeout: float | None = None) -> dict[str, Any]:
        """Pull every finished file of the session from each connected client (SHA-256 verified)."""
        with self._op_lock:
            ids = clients or self.registry.alive()
            out = {}
            for c in ids:
                try:
                    out[c] = collect_client(self.z, self.keys, c, self.session.name, self.data_dir,
                                            timeout=timeout or self.timeout)
                except HandleError as exc:
                    out[c] = {"ok": False, "error": str(exc), "files": []}
            with self._doc_lock:
                self.session.doc.setdefault("collected", {}).update(
                    {c: {"t_ns": self.clock(), "ok": r["ok"], "files": [f["path"] for f in r["files"]
                                                                           if f["status"] in ("copied", "present")]}
                     for c, r in out.items()})
                self._save()
            return {"session": self.session.name, "clients": out,
                    "folder": os.path.abspath(os.path.join(self.data_dir, self.session.name))}

    def subscribe_live(self, cid: str = "*", size: int = 256):
        """A subscriber to the clients' decimated live samples, on a ring buffer.

        ``sub.recv()`` / ``sub.try_recv()`` give samples (key
        ``<prefix>/clients/<id>/live/<stream>``, JSON ``{t_ns, seq, values}``);
        when the reader falls behind the oldest are dropped, never the session
        stalled. Undeclare it when done.
        """
        import zenoh

        if cid != "*":
            P.check_name(cid, "client id")
        return self.z.declare_subscriber(self.keys.live_any(cid), zenoh.handlers.RingChannel(size))

    def call(self, cid: str, op: str, **fields: Any) -> dict[str, Any]:
        """Send one command to a client and return its reply (raises on error)."""
        return P.call(self.z, self.keys.client_cmd(cid), op, timeout=self.timeout, **fields)

    # -- helpers ----------------------------------------------------------------------------
    def _targets(self, clients: list[str] | None) -> list[str]:
        alive = self.registry.alive()
        if clients:
            missing = [c for c in clients if c not in alive]
            if missing:
                raise CoordinatorError(f"not connected: {', '.join(missing)}")
            return list(clients)
        if not alive:
            raise CoordinatorError("no clients are connected")
        return alive

    def _fan_out(self, ids: list[str], op: str, **fields: Any) -> dict[str, dict[str, Any]]:
        """``op`` to every client at once, one deadline for all; ``{id: {"ok": ..., ...}}`` in ``ids`` order.

        Every reply is checked (:func:`_client_reply`) before it goes into the manifest."""
        arrived: dict[str, int] = {}

        def each(cid: str, result) -> None:
            arrived[cid] = self.clock()
            if isinstance(result, HandleError):
                log.warning("%s %s: %s", cid, op, result)
        res = P.call_many(self.z, {c: self.keys.client_cmd(c) for c in ids}, op, timeout=self.timeout,
                          on_result=each, **fields)

        def checked(c: str) -> dict[str, Any]:
            try:
                if isinstance(res[c], HandleError):
                    raise res[c]
                return {**_client_reply(c, op, res[c]), "ok": True}
            except HandleError as exc:
                return {"ok": False, "error": str(exc), **({"silent": True} if isinstance(exc, P.NoReplyError) else {})}
        return {c: checked(c) | {"reply_ns": arrived.get(c)} for c in ids}

    def _foreign_runs(self) -> str:
        """Clients recording a run of another session (this coordinator was started with another --session)."""
        seen = {}
        for c, e in self.registry.snapshot().items():
            run = (e["status"] or {}).get("run")
            if e["alive"] and run:
                seen.setdefault((run["session"], run["run"]), []).append(c)
        return "".join(f"; {', '.join(ids)} record session {s} run {n}: restart the coordinator with --session {s} to stop it"
                       for (s, n), ids in seen.items())

    def _recording(self, sess: str, number: int) -> list[str]:
        out = []
        for c, e in self.registry.snapshot().items():
            run = (e["status"] or {}).get("run")
            if e["alive"] and run and run.get("session") == sess and run.get("run") == number:
                out.append(c)
        return out

    def _wait_closed(self, ids: list[str], sess: str, number: int, timeout: float) -> dict[str, dict]:
        def done(clients):
            return all(_closed_run(clients.get(c), sess, number) is not None or not clients[c].alive for c in ids)
        self.registry.wait(done, timeout)
        return {c: _closed_run(self.registry.get(c), sess, number) for c in ids}

    def _client_result(self, cid: str, reply: dict, last: dict | None) -> dict[str, Any]:
        e = self.registry.get(cid)
        st = (e.status if e else None) or {}
        out: dict[str, Any] = {"alive": bool(e and e.alive)}
        if not reply["ok"]:
            out["error"] = reply.get("error", "")
        if last is None:
            out.setdefault("error", "files not reported closed (client lost or still closing)")
            return out
        out.update({"closed": last["closed"], "reason": last["reason"], "counts": last["counts"],
                    "files": last["files"], "dropped": last["dropped"], "parse_errors": last["parse_errors"],
                    "outages": last.get("outages", []), "clock": st.get("clock")})
        if last.get("file_counts") is not None:
            out["file_counts"] = last["file_counts"]
        if last.get("stop_late_ns"):
            out["stop_late_ns"] = last["stop_late_ns"]
        return out

    @staticmethod
    def _actual_times(run: dict[str, Any]) -> None:
        """First and last sample of the run on the coordinator clock (client times + offsets)."""
        firsts, lasts = [], []
        for entry in run["clients"].values():
            off = (entry.get("clock") or {}).get("offset_ns") or 0
            for c in (entry.get("counts") or {}).values():
                if c.get("first_t_ns") is not None:
                    firsts.append(c["first_t_ns"] + off)
                    lasts.append(c["last_t_ns"] + off)
        run["actual_start_ns"] = min(firsts) if firsts else None
        run["actual_stop_ns"] = max(lasts) if lasts else None


LIVE_LAG_NS = 1_000_000_000


def _closed_run(entry, sess: str, number: int) -> dict | None:
    st = (entry.status if entry is not None else None) or {}
    last = st.get("last_run")
    if last and last.get("session") == sess and last.get("run") == number and not (
            st.get("run") and st["run"].get("run") == number and st["run"].get("session") == sess):
        return last
    return None


def _start_result(prepared: dict[str, Any], started: dict[str, Any] | None) -> dict[str, Any]:
    """A client's run-start result: its start's reply (its prepare's, when it was sent none), and
    ``streaming: False`` when its prepare said that its device did not stream yet."""
    res = dict(started if started is not None else prepared)
    if prepared.get("ok") and prepared.get("streaming") is False:
        res["streaming"] = False
    return res


def _lost_text(entry) -> str:
    when = time.strftime("%H:%M:%S", time.localtime(entry.lost_ns / 1e9)) if entry and entry.lost_ns else "?"
    return f"client lost (disconnected at {when}); its files stay on the client, collect them when it is back"


def _client_reply(cid: str, op: str, reply: dict[str, Any]) -> dict[str, Any]:
    """Check a client's answer before it goes into the manifest and to the operator."""
    if op in ("prepare", "start", "stop") and reply.get("id") != cid:
        raise P.ProtocolError(f"{cid} {op}: the reply names client {str(reply.get('id'))[:64]!r}")
    if op == "start":
        P.check_int(reply.get("client_ns"), f"{cid} start: client_ns", lo=0)
        if reply.get("offset_ns") is not None:
            P.check_int(reply.get("offset_ns"), f"{cid} start: offset_ns")
    if op == "prepare" and not reply.get("already"):
        files = reply.get("files")
        if not isinstance(files, list) or not all(isinstance(f, str) for f in files):
            raise P.ProtocolError(f"{cid} prepare: the reply has no list of files")
        for f in files:
            P.check_relpath(f)
    return reply


def _seconds(value: Any) -> float:
    if isinstance(value, bool) or not isinstance(value, (int, float)) or not 0 <= value <= 3600:
        raise P.ProtocolError(f"at_s must be a number of seconds in [0, 3600], not {value!r}")
    return float(value)
