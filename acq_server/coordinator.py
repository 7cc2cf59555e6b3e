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

import logging
import os
import queue
import shutil
import tempfile
import threading
import time
from collections.abc import Callable
from concurrent.futures import ThreadPoolExecutor
from typing import Any

from acq_common import messages
from acq_common.cli import clock_time
from acq_common.errors import CoordinatorError, HandleError
from acq_common.experiment import check_note_kind, check_run_meta
from acq_common.zenoh_config import ZenohSettings, exposure, open_session
from formats.coverage import COMPLETE, INCOMPLETE, client_reasons

from . import experiment_record
from .adoption import RunAdoption
from .audit import AUDIT_FILE, AuditLog, session_identity, watch_links
from .collect import collect_client
from .notes import RunNotes
from .owed import OWED_CLOSE_WAIT_S, OwedStops
from .registry import Registry
from .run_results import (
    actual_times,
    client_reply,
    client_result,
    closed_run,
    coverage,
    live_coverage,
    lost_text,
    start_result,
)
from .secure_router import AccessReload, secure_configs
from .session import SessionManifest

log = logging.getLogger("handle.coordinator")
STATUS_RING = 4096  # statuses held for the registry's thread: 16 s of 256 clients
RECENT_RUNS = 20  # runs of the session in a status reply (the console lists them with their verdicts)


class Coordinator(RunAdoption, RunNotes, OwedStops, AccessReload):
    """The lab's coordinator, and the router that clients and operator tools connect to.

    With a roles file the router and the coordinator are two Zenoh sessions in
    one process, the coordinator logged in to its router with a credential of
    its own (:mod:`.secure_router`). Without access control the coordinator
    serves from the router's own session (nothing to enforce, and one network
    hop less for every command and time probe). Notes are :mod:`.notes`, the
    registry's events and the adoption of a run :mod:`.adoption`, and a run's
    recorded results :mod:`.run_results`.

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
        self._own_ep, self._own_password = "", ""  # the coordinator session's endpoint and login (with roles)
        self.settings = settings or ZenohSettings()
        self.keys = messages.Keys(self.settings.prefix)
        self.clock = clock
        self.timeout = command_timeout
        self.session = SessionManifest.open(data_dir, session)
        os.makedirs(self.session.folder, exist_ok=True)
        self.audit = AuditLog(os.path.join(self.session.folder, AUDIT_FILE), clock)  # docs/security.md
        if self.session.doc.get("audit") != AUDIT_FILE:
            self.session.doc["audit"] = AUDIT_FILE
            self.session.save()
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
        self._operator: Callable[[dict[str, Any]], Any] = self._operate  # audited once open
        self._init_owed()
        self._init_inherited()

    # -- lifecycle ---------------------------------------------------------------------
    def open(self) -> "Coordinator":
        import zenoh

        if self.warning:
            log.warning("%s", self.warning)
        try:
            if self.settings.roles_file:
                self._private = tempfile.mkdtemp(prefix="handle-coordinator-")  # mode 0700: the generated login
                router_conf, own_conf, own_ep, self._own_password = secure_configs(self.settings, self._private)
                self._own_ep = own_ep
                self.router = open_session(router_conf, "coordinator: cannot start the router")
                z = self.z = open_session(own_conf, "coordinator: cannot log in to its own router", [own_ep])
            else:  # no access control: the router's own session serves, one hop less (bench_coordinator --secure)
                z = self.z = self.router = open_session(self.settings.router_config(), "coordinator")
        except BaseException:
            self._close_sessions()
            raise
        # On a ring: a callback's queue (256, Zenoh's default) that fills while the coordinator is
        # busy stops Zenoh reading the links the statuses come on, and with them every reply of
        # those clients (hundreds of clients, a status each a second). A status is the client's
        # whole state: when the registry's thread falls behind, the oldest are the ones to drop.
        status_sub = z.declare_subscriber(self.keys.status_any, zenoh.handlers.RingChannel(STATUS_RING))
        self._entities = [
            # The time service answers in Zenoh's own thread: it only decodes and stamps, never waits,
            # and a hand-over to a Python thread per probe would delay the replies (and so widen every
            # client's offset bound) when hundreds of clients probe.
            z.declare_queryable(self.keys.time, zenoh.handlers.Callback(self._on_time, indirect=False)),
            z.declare_queryable(self.keys.coord_cmd, self._on_command),
            z.declare_queryable(self.keys.coord_status, self._on_status_query),
            status_sub,
            z.liveliness().declare_subscriber(self.keys.clients_any, self.registry.on_liveliness, history=True),
        ]
        self._links = watch_links(self.router, self.audit)
        self._operator = self.audit.audited(self._operator, lambda m: session_identity(self.router, m.get("by")))
        self._worker = threading.Thread(target=self._serve_requests, name="coord-cmd", daemon=True)
        self._worker.start()
        self._status_thread = threading.Thread(target=self._take_statuses, args=(status_sub,), name="coord-status",
                                               daemon=True)
        self._status_thread.start()
        log.info("coordinator up: session %s, listening on %s%s", self.session.name,
                 ", ".join(self.settings.listen or [messages.DEFAULT_LISTEN]),
                 ", access control on" if self.settings.roles_file else "")
        return self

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
            self.audit.close()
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
        self._close_owed()
        self._close_sessions()
        self.audit.close()

    def __enter__(self) -> "Coordinator":
        return self.open()

    def __exit__(self, *exc) -> None:
        self.close()

    # -- time service and operator command queue ---------------------------------------
    def _on_time(self, query) -> None:
        t2 = self.clock()
        try:
            msg = messages.decode(query.payload.to_bytes() if query.payload is not None else b"", ops=("time",))
            cid = msg.get("id")
            extra = {} if cid is None else {"known": self.registry.is_alive(messages.check_name(cid, "client id"))}
            if cid is not None:
                self.audit.time_probe(cid, extra["known"])
        except messages.ProtocolError as exc:
            query.reply_err(messages.error(str(exc)))
            return
        query.reply(query.key_expr, messages.encode({"ok": True, "t2": t2, **extra, "t3": self.clock()}))

    def _take_statuses(self, sub) -> None:
        """The clients' statuses, from the subscriber's ring, until it is undeclared."""
        for sample in sub:
            try:
                self.registry.on_status(sample)
            except Exception:  # one bad status must not end the registry's updates
                log.exception("status on %s not taken", sample.key_expr)

    def _on_status_query(self, query) -> None:
        # read-only: the viewer role may ask this, not coord/cmd
        messages.serve(query, lambda msg: messages.ok(**self.status()), ("status",), log)

    def _on_command(self, query) -> None:
        # status and notes answer at once (even during a long collect); the rest waits its turn
        try:
            op = messages.decode(query.payload.to_bytes() if query.payload is not None else b"").get("op")
        except messages.ProtocolError:
            op = None
        if op in ("status", "note"):
            messages.serve(query, self._operator, messages.COORD_OPS, log)
        else:
            self._requests.put(query)

    def _serve_requests(self) -> None:
        # Operator commands call clients and wait; they run here, not in Zenoh's callback threads.
        while True:
            q = self._requests.get()
            if q is None:
                return
            with q:
                messages.serve(q, self._operator, messages.COORD_OPS, log)

    def _operate(self, msg: dict[str, Any]) -> bytes:
        op = msg["op"]
        if op == "status":
            return messages.ok(**self.status())
        if op == "run_start":
            name = msg.get("name") or ""
            at_s = _seconds(msg.get("at_s", 0.5))
            clients = msg.get("clients")
            if clients is not None:
                if not isinstance(clients, list) or len(clients) > 1000:
                    raise messages.ProtocolError("clients must be a list of client ids")
                clients = [messages.check_name(c, "client id") for c in clients]
            return messages.ok(**self.run_start(name=name, at_s=at_s, clients=clients, meta=check_run_meta(msg.get("meta"))))
        if op == "run_stop":
            return messages.ok(**self.run_stop(at_s=_seconds(msg.get("at_s", 0.5))))
        if op == "note":
            return messages.ok(**self.note(messages.check_text(msg.get("text"), "note"), kind=check_note_kind(msg.get("kind")),
                                    wait=False))
        if op == "experiment":
            return messages.ok(**self.experiment(msg))
        res = self.collect()
        res.pop("folder", None)  # the server's absolute paths stay off the network (docs/security.md)
        return messages.ok(**res)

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
        """The session, the current run and every client's state (with the run's coverage so far)."""
        self._settle_inherited()
        with self._doc_lock:
            run = self.session.current_run()
            if run is not None and run["number"] in self._inherited and not self._recording(self.session.name,
                                                                                             run["number"]):
                run = None  # left open by the coordinator before, and no client has said it records it yet
            clients = self.registry.snapshot()
            if run is not None and run.get("scheduled_start_ns"):
                for cid, e in clients.items():
                    if cid in run["clients"]:
                        e["coverage"] = live_coverage(run, e)
            # no server paths: the status goes to every operator and viewer
            return {"session": self.session.name, "t_ns": self.clock(), "statuses_missed": self.registry.statuses_missed,
                    "run": run, "runs": len(self.session.runs),
                    "recent_runs": [r for r in self.session.runs[-RECENT_RUNS:] if r is not run],
                    "clients": clients}

    def run_start(self, name: str = "", at_s: float = 0.5, clients: list[str] | None = None,
                  meta: dict[str, Any] | None = None) -> dict[str, Any]:
        """Prepare every (or the given) connected client, then start them all at now + ``at_s``.

        ``meta`` is the run's experiment metadata (task, condition, participant,
        repetition, protocol: :func:`acq_common.experiment.check_run_meta`): it goes
        into the run's record and into every client's files.
        """
        if name:
            messages.check_name(name, "run name")
        meta = check_run_meta(meta)
        with self._op_lock:
            self._await_deliveries(self.timeout + OWED_CLOSE_WAIT_S)
            self._settle_inherited(wait=True)
            with self._doc_lock:
                cur = self.session.current_run()
                if cur is not None:
                    raise CoordinatorError(f"run {cur['number']} is still {cur['state']}; stop it first (handle run stop)")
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
            results = {c: start_result(prep[c], started.get(c)) for c in ids}
            with self._doc_lock:
                for c in ids:
                    res = results[c]
                    run["clients"][c] = {"prepared": prep[c]["ok"], "started": c in started and started[c]["ok"],
                                         "error": res.get("error", ""),
                                         **{k: res[k] for k in ["late_ns", "streaming"] if k in res}}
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
            self._settle_inherited(wait=True)
            with self._doc_lock:
                run = self.session.current_run()
                ended = self._ended_recorders() if run is None else {}
                if run is None and not ended:
                    raise CoordinatorError(f"no run is in progress in session {self.session.name}{self._foreign_runs()}")
            if run is None:  # ended here, still recorded there: their owed stops, now
                return self._stop_ended(max(ended))
            with self._doc_lock:
                number, sess = run["number"], self.session.name
                ids = sorted(set(run["clients"]) | set(self._recording(sess, number)))
            at_ns = self.clock() + int(at_s * 1e9)
            alive = set(self.registry.alive())
            res = self._fan_out([c for c in ids if c in alive], "stop", session=sess, run=number, at_ns=at_ns)
            res.update({c: {"ok": False, "error": lost_text(self.registry.get(c))} for c in ids if c not in alive})
            wait = at_s + 5.0 if timeout is None else timeout
            closed = self._wait_closed([c for c in ids if res[c]["ok"]], sess, number, wait)
            with self._doc_lock:
                run["scheduled_stop_ns"] = at_ns
                for c in ids:
                    entry = run["clients"].setdefault(c, {})
                    entry.update(client_result(self.registry.get(c), res[c], closed.get(c)))
                    if not res[c]["ok"] and closed.get(c) is None:
                        self._owe(entry, "stop", at_ns, self.clock())
                    entry["coverage"] = coverage(run, entry, closed.get(c))
                actual_times(run)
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
            messages.check_name(cid, "client id")
        assert self.z is not None, "subscribe_live needs the coordinator open"
        return self.z.declare_subscriber(self.keys.live_any(cid), zenoh.handlers.RingChannel(size))

    def call(self, cid: str, op: str, **fields: Any) -> dict[str, Any]:
        """Send one command to a client and return its reply (raises on error)."""
        return messages.call(self.z, self.keys.client_cmd(cid), op, timeout=self.timeout, **fields)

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

        Every reply is checked (:func:`.run_results.client_reply`) before it goes into the manifest."""
        arrived: dict[str, int] = {}

        def each(cid: str, result) -> None:
            arrived[cid] = self.clock()
            if isinstance(result, HandleError):
                log.warning("%s %s: %s", cid, op, result)
        res = messages.call_many(self.z, {c: self.keys.client_cmd(c) for c in ids}, op, timeout=self.timeout,
                          on_result=each, **fields)

        def checked(c: str) -> dict[str, Any]:
            try:
                if isinstance(reply := res[c], HandleError):
                    raise reply
                return {**client_reply(c, op, reply), "ok": True}
            except HandleError as exc:
                return {"ok": False, "error": str(exc), **({"silent": True} if isinstance(exc, messages.NoReplyError) else {})}
        return {c: checked(c) | {"reply_ns": arrived.get(c)} for c in ids}

    def _foreign_runs(self) -> str:
        """Clients recording a run of another session (this coordinator was started with another --session)."""
        seen: dict[tuple[str, int], list[str]] = {}
        for c, e in self.registry.snapshot().items():
            run = (e["status"] or {}).get("run")
            if e["alive"] and run and run.get("session") != self.session.name:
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

    def _wait_closed(self, ids: list[str], sess: str, number: int, timeout: float) -> dict[str, dict[str, Any] | None]:
        def done(clients):
            return all(closed_run(clients.get(c), sess, number) is not None or not clients[c].alive for c in ids)
        self.registry.wait(done, timeout)
        return {c: closed_run(self.registry.get(c), sess, number) for c in ids}


def _seconds(value: Any) -> float:
    if isinstance(value, bool) or not isinstance(value, (int, float)) or not 0 <= value <= 3600:
        raise messages.ProtocolError(f"at_s must be a number of seconds in [0, 3600], not {value!r}")
    return float(value)
