"""Coordinator and operator commands: ``handle server`` and ``router`` (their programs in
:mod:`.programs`), ``status``, ``run``, ``collect``.

``handle server`` runs the coordinator (a Zenoh router). The operator
commands open a short client session to it and call its command queryable;
they print one line per client and exit non-zero when something failed.

lab.toml::

    [server]
    data = "/srv/handle/data"
    session = "2025-06-01-pilot"     # optional; default: a new timestamped session
    [zenoh]
    listen = ["tls/0.0.0.0:7447"]
    [zenoh.tls]
    certificate = "certs/server.pem"
    private_key = "certs/server.key"
    [zenoh.auth]
    dictionary_file = "users.txt"
"""

from __future__ import annotations

import argparse
import os
import re
import sys
from typing import Any

from .programs import run_router, run_server


def register(subparsers) -> None:
    from acq_common.cli import ExamplesFormatter
    from acq_common.zenoh_config import add_zenoh_args

    p = subparsers.add_parser(
        "server", formatter_class=ExamplesFormatter, help="run the coordinator (Zenoh router, registry, runs, collection)",
        description="Run the lab's coordinator: a Zenoh router the clients and operator commands connect to. "
                    "It keeps the session (runs, notes, clients) in DATA/SESSION/session.json and collects "
                    "the clients' files into DATA/SESSION/run-NNN/. Runs until Ctrl-C or SIGTERM.")
    p.add_argument("--data", help="folder for session manifests and collected files (default ./data)")
    p.add_argument("--config", help="lab.toml with [server] and [zenoh] tables")
    p.add_argument("--session", help="session name, resumed if DATA/NAME/session.json exists (default: a new YYYYmmdd-HHMMSS)")
    p.add_argument("--normal-priority", action="store_true",
                   help="run at normal scheduling priority. By default the coordinator asks for nice -10 (where "
                        "allowed: CAP_SYS_NICE or 'ulimit -e'): its time service and run commands are on the "
                        "critical path of every scheduled start")
    add_zenoh_args(p, server=True)
    p.set_defaults(func=run_server)

    p = subparsers.add_parser(
        "router", formatter_class=ExamplesFormatter,
        help="run a room's Zenoh router: its clients connect here, it peers with the coordinator's",
        description="A plain Zenoh router for one room or subnet of the lab. Clients of the room connect to it "
                    "(--connect of handle client), it connects to the coordinator's router and to other rooms' "
                    "routers, and everything the lab sends is routed through it. With --roles (and mutual TLS) "
                    "it enforces the lab's roles.toml on its room, as the coordinator's router does; SIGHUP makes "
                    "it read its files again. See docs/topology.md.",
        epilog="examples:\n  handle router --listen tcp/0.0.0.0:7447 --connect tcp/lab-server:7447 --insecure-open-network\n"
               "  handle router --config room-a.toml\n"
               "  handle router --listen tls/0.0.0.0:7447 --connect tls/lab-server:7447 --mtls --tls-cert room-a.pem "
               "--tls-key room-a.key --tls-ca ca.pem --roles roles.toml\n"
               "  kill -HUP PID    # read roles.toml and users.txt again (revocation; every session reconnects)")
    p.add_argument("--config", help="a TOML file with a [zenoh] table (listen, connect, tls, auth)")
    p.add_argument("--connect", action="append", metavar="ENDPOINT",
                   help="router to peer with: the coordinator's, or another room's (repeatable; at least one)")
    add_zenoh_args(p, server=True)
    p.set_defaults(func=run_router)

    p = subparsers.add_parser(
        "status", formatter_class=ExamplesFormatter, help="show the session, the current run and every client",
        description="Ask the coordinator for the session, the current run and, per client, its state, "
                    "device, stream rates, drops, clock offset and samples written per stream. "
                    + OPERATOR_NOTE)
    operator_args(p)
    p.add_argument("--json", action="store_true", help="print the raw status as JSON")
    p.set_defaults(func=cmd_status)

    run = subparsers.add_parser(
        "run", formatter_class=ExamplesFormatter, help="start, stop or annotate a run",
        description="Numbered runs of the session: 'start' prepares every client and starts them at one "
                    "coordinator instant, 'stop' stops them together, 'note' annotates the current run.")
    rsub = run.add_subparsers(dest="run_command", metavar="ACTION", required=True)
    p = rsub.add_parser("start", formatter_class=ExamplesFormatter, help="prepare every client and start them together",
                        description="Prepare every connected client (or the --client ones: files opened, device "
                                    "streaming), then start them all at one coordinator instant. " + OPERATOR_NOTE)
    operator_args(p)
    p.add_argument("--name", default="", help="run name (letters, digits, _ . -)")
    p.add_argument("--at", default="+0.5s", help="start this far ahead of now, e.g. +0.5s, +2s, +500ms")
    p.add_argument("--client", action="append", dest="clients", help="only these clients (repeatable)")
    p.set_defaults(func=cmd_run_start)
    p = rsub.add_parser("stop", formatter_class=ExamplesFormatter, help="stop the current run on every client together",
                        description="Stop the current run on every client at one coordinator instant; prints "
                                    "how each file closed and its samples per stream. " + OPERATOR_NOTE)
    operator_args(p)
    p.add_argument("--at", default="+0.5s", help="stop this far ahead of now")
    p.set_defaults(func=cmd_run_stop)
    p = rsub.add_parser("note", formatter_class=ExamplesFormatter, help="annotate the current run",
                        description="Add a timestamped note to the current run (in session.json). With no run "
                                    "in progress it is an error. " + OPERATOR_NOTE)
    operator_args(p)
    p.add_argument("text", help="note text")
    p.set_defaults(func=cmd_run_note)
    p = rsub.add_parser("mark", help="put a marker (a short label, e.g. from the protocol's markers) on the current run")
    operator_args(p)
    p.add_argument("label", help="marker label (letters, digits, _ . -)")
    p.set_defaults(func=cmd_run_mark)

    p = subparsers.add_parser(
        "collect", formatter_class=ExamplesFormatter, help="pull every client's files of the session, verified by SHA-256",
        description="Make the coordinator pull every finished file of the session from each connected client "
                    "into its own data folder, DATA/SESSION/run-NNN/CLIENT.xml|.mcap (DATA is the --data of "
                    "'handle server', on its machine), each checked by SHA-256; interrupted transfers resume "
                    "when run again. Prints every file and the folder. " + OPERATOR_NOTE)
    operator_args(p, timeout=3600.0)
    p.set_defaults(func=cmd_collect)


OPERATOR_NOTE = ("The coordinator is found at --connect, else $HANDLE_CONNECT (e.g. tcp/lab-server:7447), "
                 "else the [zenoh] connect of --config or $HANDLE_CONFIG, else tcp/127.0.0.1:7447.")


def operator_args(p: argparse.ArgumentParser, timeout: float = 30.0) -> None:
    from acq_common.zenoh_config import add_zenoh_args

    p.add_argument("--config", help="lab.toml or client.toml with a [zenoh] table (default: $HANDLE_CONFIG)")
    p.add_argument("--timeout", type=float, default=timeout,
                   help=f"seconds to wait for the coordinator's answer (default {timeout:g})")
    add_zenoh_args(p)


def _call(args: argparse.Namespace, op: str, **fields: Any) -> dict[str, Any]:
    from acq_common import messages
    from acq_common.errors import ConfigError, CoordinatorError
    from acq_common.zenoh_config import load_config, open_session, settings_from

    conf, base = load_config(args)
    settings = settings_from(args, conf, base)
    where = settings.where()
    endpoints = settings.connect or [messages.DEFAULT_CONNECT]
    keys = messages.Keys(settings.prefix)
    key = keys.coord_status if op == "status" else keys.coord_cmd  # viewers may ask the status only
    with open_session(settings.client_config(wait=False), f"cannot reach the coordinator at {where}", endpoints) as z:
        try:
            # who asks, for the coordinator's audit log (the router checked the credential)
            by = {"name": _identity(settings), "session": str(z.zid())}
            res = messages.call(z, key, op, timeout=args.timeout, by=by, **fields)
        except messages.RefusedError as exc:
            if not (settings.user or settings.tls_mtls):  # no credentials, so no roles: not a coordinator
                raise _not_a_coordinator(where, args.timeout) from exc
            raise ConfigError(f"the coordinator at {where} refused '{op}': {_who(settings)} is not allowed to do that "
                              "(the lab's access control: the role given to this name in roles.toml, see "
                              "docs/security.md), or no coordinator of this lab (--prefix) serves there") from exc
        except messages.NoReplyError as exc:
            raise _not_a_coordinator(where, args.timeout) from exc
        except messages.RemoteError as exc:
            raise CoordinatorError(f"the coordinator refused: {exc}") from exc
    if not isinstance(res, dict) or res.get("ok") is not True:
        raise messages.ProtocolError(f"the reply of the coordinator at {where} to '{op}' is not a success reply")
    return res


def _not_a_coordinator(where: str, timeout: float):
    from acq_common.errors import ConfigError

    return ConfigError(
        f"no coordinator answered at {where} within {timeout:g} s: something accepted the "
        "connection, but it is not a 'handle server' of this lab (check the address and port, and "
        "--prefix if the lab sets one), or it is busy (a longer --timeout waits more)")


def _identity(settings) -> str | None:
    """The login or certificate name this command shows the router (None without credentials)."""
    if settings.user:
        return settings.user
    if settings.tls_mtls and settings.tls_certificate:
        from acq_common.errors import CredentialError

        from .credentials import common_name

        try:
            return common_name(settings.tls_certificate)
        except CredentialError:
            return None
    return None


def _who(settings) -> str:
    if settings.user:
        return f"the login {settings.user!r}"
    if settings.tls_mtls and settings.tls_certificate:
        from acq_common.errors import CredentialError

        from .credentials import common_name

        try:
            return f"the certificate {common_name(settings.tls_certificate)!r}"
        except CredentialError:
            return "this certificate"
    return "a session without credentials"


def _reply_checked(what: str):
    """Formatting a reply never ends in a traceback: a reply of the wrong shape is a clear error."""
    import functools

    def wrap(fn):
        @functools.wraps(fn)
        def run(args):
            from acq_common import messages
            from acq_common.errors import HandleError

            try:
                return fn(args)
            except HandleError:
                raise
            except (KeyError, TypeError, ValueError, AttributeError, IndexError) as exc:
                raise messages.ProtocolError(f"the coordinator's reply to '{what}' is malformed ({type(exc).__name__}: "
                                      f"{exc}); nothing was changed here. Is a genuine coordinator answering? "
                                      "(docs/security.md)") from exc
        return run
    return wrap


def _expect(res: dict[str, Any], what: str, **types: Any) -> None:
    """Check the top-level fields of a reply."""
    from acq_common import messages

    for name, kind in types.items():
        if not isinstance(res.get(name), kind) or (kind is int and isinstance(res.get(name), bool)):
            raise messages.ProtocolError(f"the coordinator's reply to '{what}' has a bad {name!r}: {str(res.get(name))[:80]!r}")


def parse_at(text: str) -> float:
    """``+0.5s``, ``2``, ``+500ms`` -> seconds from now."""
    from acq_common.errors import ConfigError

    m = re.fullmatch(r"\+?\s*(\d+(?:\.\d*)?|\.\d+)\s*(ms|s)?", text.strip())
    if not m:
        raise ConfigError(f"--at {text!r}: give a delay such as +0.5s or +500ms")
    value = float(m.group(1))
    return value / 1000 if m.group(2) == "ms" else value


def _fmt_ns(t_ns: int | None) -> str:
    from acq_common.cli import clock_time

    return clock_time(t_ns)


@_reply_checked("status")
def cmd_status(args: argparse.Namespace) -> int:
    st = _call(args, "status")
    _expect(st, "status", session=str, runs=int, clients=dict, run=(dict, type(None)))
    if args.json:
        import json

        print(json.dumps(st, indent=1))
        return 0
    run = st.get("run")
    _out(f"session {st['session']}  runs {st['runs']}  "
          + (f"current run {run['number']} {run['name']!r} {run['state']}" if run else "no run in progress"))
    if st.get("statuses_missed"):
        _out(f"  WARNING {st['statuses_missed']} client status(es) dropped: the coordinator fell behind "
             "(its status ring was full); the states shown are the latest taken")
    for cid, c in st["clients"].items():
        s = c.get("status") or {}
        clock = s.get("clock") or {}
        rates = ", ".join(f"{k.split('/', 1)[-1]} {v:g} Hz" for k, v in (s.get("rates") or {}).items())
        off = f"offset {clock['offset_ns'] / 1e6:+.3f} ms ±{clock['error_ns'] / 1e6:.3f}" if clock else "offset ?"
        err = f"  ERROR {s['error']}" if s.get("error") else ""
        if clock.get("warning"):
            err += f"  CLOCK {clock['warning']}"
        if (s.get("clock_slew") or {}).get("warning"):
            err += f"  CLOCK {s['clock_slew']['warning']}"
        if s.get("run"):
            err = f"  run {s['run']['run']}: {_stream_counts(s['run'].get('counts'))} written" + err
        if c.get("coverage"):
            from formats.coverage import summary_line

            err += f"  [{summary_line(c['coverage'])}]"
        state = c["state"]
        if s.get("device_state") == "closed" and s.get("device_error") and c.get("alive", True):
            state = f"{state}, device not connected (retrying: {s['device_error']})"
        if s.get("device_state") == "lost" and c.get("alive", True):
            out = s.get("device_outage") or {}
            since = f" since {_fmt_ns(out['t_ns'])}" if out.get("t_ns") else ""
            state = f"{state}, device lost{since} (reconnecting: {s.get('device_error') or out.get('text', '?')})"
            rates = "-"
        _out(f"  {cid:<16} {state:<10} {c.get('device') or '?':<12} {rates or '-'}  drops {s.get('dropped', 0)}"
              f"  parse errors {s.get('parse_errors', 0)}  rejected {sum((s.get('rejected') or {}).values())}"
              f"  {off}{err}")
    if not st["clients"]:
        print("  no clients have connected")
    return 0


def _stream_counts(counts: dict | None) -> str:
    """``joints 2180, status 22 samples``: samples per stream (streams differ in rate, so never summed)."""
    parts = [f"{name.split('/', 1)[-1]} {c['count'] if isinstance(c, dict) else c}" for name, c in (counts or {}).items()]
    return (", ".join(parts) + " samples") if parts else "no samples"


@_reply_checked("run start")
def cmd_run_start(args: argparse.Namespace) -> int:
    res = _call(args, "run_start", name=args.name, at_s=parse_at(args.at), clients=args.clients)
    _expect(res, "run start", run=int, name=str, session=str, at_ns=int, state=str, clients=dict)
    _out(f"run {res['run']} {res['name']!r} of session {res['session']}: start at {_fmt_ns(res['at_ns'])} -> {res['state']}")
    return _per_client(res["clients"], _start_line)


def _start_line(r: dict) -> str:
    """One client's start: its instant on its own clock, and whether the start or its device came late."""
    from acq_common.messages import START_HOLD_NS

    line = f"starts at {_fmt_ns(r.get('client_ns'))} on its own clock"
    late = r.get("late_ns")
    if isinstance(late, int) and late > 0:
        line += (f"; the start reached it {late / 1e9:.3f} s after that instant (its files begin at the instant "
                 f"all the same: a client keeps its last {START_HOLD_NS / 1e9:g} s of samples until a start comes)")
    if r.get("streaming") is False:
        line += "; WARNING its device was not streaming yet when it was prepared: its first samples may come after the start"
    return line


EXIT_INCOMPLETE = 3  # `run stop`: the run ended, but some client's recording is incomplete


@_reply_checked("run stop")
def cmd_run_stop(args: argparse.Namespace) -> int:
    """Stop the run; one line per client: ``complete`` or ``incomplete`` and why.

    Exit code 0: every client complete; :data:`EXIT_INCOMPLETE` (3): at least one
    client incomplete (lost, failed, or its recording has holes); 1: the stop itself
    failed (no run, no coordinator).
    """
    from formats.coverage import COMPLETE, summary_line

    res = _call(args, "run_stop", at_s=parse_at(args.at))
    _expect(res, "run stop", run=int, session=str, at_ns=int, clients=dict)
    _out(f"run {res['run']} of session {res['session']}: stop at {_fmt_ns(res['at_ns'])}")
    bad = 0
    for cid, r in res["clients"].items():
        cov = r.get("coverage") or {"verdict": "incomplete", "reasons": ["no verdict"]}
        counts = ", ".join(f"{k}: {v['count']}" for k, v in (r.get("counts") or {}).items()) or "no samples"
        closed = f"closed {r.get('closed')}" if r.get("closed") else "FAILED " + (r.get("error") or "not closed")
        jumps = (r.get("clock") or {}).get("jumps")
        flag = f"; {jumps} clock offset jump(s) refused and flagged in the files" if jumps else ""
        if r.get("file_counts"):  # after a write error: what each file holds, counted from it
            closed += "; files hold " + ", ".join(f"{os.path.basename(f)} {sum(c.values())}"
                                                  for f, c in r["file_counts"].items())
        if cov["verdict"] == COMPLETE:
            _out(f"  {cid:<16} complete  {closed}; {counts}{flag}")
        else:
            bad += 1
            _out(f"  {cid:<16} {summary_line(cov)}\n  {'':<16} {closed}; {counts}{flag}")
    if bad:
        print(f"run {res['run']} is incomplete: {bad} client(s) incomplete", file=sys.stderr)
        return EXIT_INCOMPLETE
    return 0


@_reply_checked("run note")
def cmd_run_note(args: argparse.Namespace) -> int:
    res = _call(args, "note", text=args.text)
    _expect(res, "run note", session=str)
    _out(f"note added to run {res['run']} of session {res['session']}")
    return 0


@_reply_checked("run mark")
def cmd_run_mark(args: argparse.Namespace) -> int:
    res = _call(args, "note", text=args.label, kind="marker")
    _expect(res, "run mark", session=str)
    where = f"run {res['run']}" if res.get("run") else "the session"
    _out(f"marker {args.label!r} added to {where} of session {res['session']} at {_fmt_ns(res['t_ns'])}")
    return 0


EXIT_UNCLEAN = 3  # `collect`: every file came, but some did not close cleanly


@_reply_checked("collect")
def cmd_collect(args: argparse.Namespace) -> int:
    """Collect the session; exit 1 when a file could not be fetched, :data:`EXIT_UNCLEAN` (3)
    when all came but some did not close cleanly (cut by a crash, disk full, error, aborted)."""
    res = _call(args, "collect")
    _expect(res, "collect", session=str, clients=dict)
    folder = f"DATA/{res['session']}"  # the coordinator's data folder: its path is not sent over the network
    _out(f"collect session {res['session']} into {folder} (on the coordinator's machine):")
    failed = unclean = 0
    tally: dict[str, int] = {}
    for cid, r in res["clients"].items():
        if r.get("error"):
            _out(f"  {cid:<16} FAILED {r['error']}")
            failed += 1
            continue
        for f in r["files"]:
            mark = "" if f["status"] in ("copied", "present") else "  <-- " + f.get("error", "")
            if f["status"] in ("copied", "present") and f.get("closed") != "clean":
                mark += f"  <-- NOT CLOSED CLEANLY ({_closed_text(f.get('closed'))})"
                unclean += 1
            _out(f"  {cid:<16} {f['path']:<28} {f['status']:<8} {f.get('size', 0):>10} B{mark}")
            failed += f["status"] not in ("copied", "present", "skipped")
            tally[f["status"]] = tally.get(f["status"], 0) + 1
        if not r["files"]:
            _out(f"  {cid:<16} no files")
    counts = ", ".join(f"{n} {status}" for status, n in sorted(tally.items())) or "no files"
    _out(f"{counts}; the session's files are in {folder}")
    if failed:
        print(f"{failed} file(s) or client(s) failed: run 'handle collect' again to resume", file=sys.stderr)
    if unclean:
        print(f"{unclean} file(s) did not close cleanly: they import with importers.load(path, strict=False)",
              file=sys.stderr)
    return 1 if failed else EXIT_UNCLEAN if unclean else 0


def _closed_text(state: str | None) -> str:
    return {"cut": "cut: no footer, the client was killed or its machine went down while recording",
            None: "unknown"}.get(state, state or "unknown")


def _per_client(clients: dict, describe, ok=lambda r: r.get("ok")) -> int:
    bad = 0
    for cid, r in clients.items():
        if r.get("error") or not ok(r):
            _out(f"  {cid:<16} FAILED {r.get('error') or describe(r)}")
            bad += 1
        else:
            _out(f"  {cid:<16} ok  {describe(r)}")
    if bad:
        _out(f"{bad} client(s) failed", file=sys.stderr)
    return 1 if bad else 0


def _out(text: str, file=None) -> None:
    """Print text that came from the network without its control characters (no terminal escapes)."""
    print("".join(c if c.isprintable() or c == "\n" else "?" for c in text), file=file or sys.stdout)
