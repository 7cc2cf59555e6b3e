"""A run's results as the coordinator records them: replies checked, per-client results and coverage.

Pure functions of the replies, statuses and registry entries: the coordinator calls them
under its manifest lock and puts what they return into the run's record.
"""

from __future__ import annotations

import time
from typing import Any

from acq_common import messages
from formats.coverage import COMPLETE, INCOMPLETE, judge_client, judge_stream

LIVE_LAG_NS = 1_000_000_000  # a live verdict leaves out the latest second: those samples may still be on their way


def coverage(run: dict[str, Any], entry: dict[str, Any], last: dict | None) -> dict[str, Any]:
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


def live_coverage(run: dict[str, Any], e: dict[str, Any]) -> dict[str, Any]:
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
    streams = rec.get("counts") or {}
    cov = judge_client(start_ns=start, stop_ns=upto, offset_ns=off, streams={},
                       dropped=rec.get("dropped", 0), closed="clean", outages=rec.get("outages"), error="",
                       parse_errors=rec.get("parse_errors", 0), rejected=rec.get("rejected"))
    cov["reasons"] = [r for r in cov["reasons"] if r != "no streams recorded"] if streams else cov["reasons"]
    for name, s in streams.items():
        # A stream's window ends at the later of ``upto`` and just after its latest sample written:
        # its count holds every sample up to there (a window ending before them counted them as
        # excess: +27 % four seconds into every run), and a stream that stalled still falls short.
        rate, last = s.get("rate_hz"), s.get("last_t_ns")
        end = upto if not rate or last is None else max(upto, last + off + int(1e9 / rate))
        first = s.get("first_t_ns")
        cov["streams"][name] = judge_stream(
            start_ns=start, stop_ns=end, rate_hz=rate, count=s.get("count", 0),
            first_ns=None if first is None else first + off, last_ns=None if last is None else last + off,
            gaps=s.get("gaps"))
    if cov["reasons"] or any(v["verdict"] != COMPLETE for v in cov["streams"].values()):
        cov["verdict"] = INCOMPLETE
    else:
        cov["verdict"] = COMPLETE
    if st.get("device_state") == "lost":
        cov["verdict"] = INCOMPLETE
        cov["reasons"].append("device lost (reconnecting)")
    return cov


def client_result(e, reply: dict, last: dict | None) -> dict[str, Any]:
    """A client's entry in a stopped run's record: its registry entry ``e``, its stop reply, its closed run."""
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

def actual_times(run: dict[str, Any]) -> None:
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



def closed_run(entry, sess: str, number: int) -> dict | None:
    st = (entry.status if entry is not None else None) or {}
    last = st.get("last_run")
    if last and last.get("session") == sess and last.get("run") == number and not (
            st.get("run") and st["run"].get("run") == number and st["run"].get("session") == sess):
        return last
    return None


def start_result(prepared: dict[str, Any], started: dict[str, Any] | None) -> dict[str, Any]:
    """A client's run-start result: its start's reply (its prepare's, when it was sent none), and
    ``streaming: False`` when its prepare said that its device did not stream yet."""
    res = dict(started if started is not None else prepared)
    if prepared.get("ok") and prepared.get("streaming") is False:
        res["streaming"] = False
    return res


def lost_text(entry) -> str:
    when = time.strftime("%H:%M:%S", time.localtime(entry.lost_ns / 1e9)) if entry and entry.lost_ns else "?"
    return f"client lost (disconnected at {when}); its files stay on the client, collect them when it is back"


def client_reply(cid: str, op: str, reply: dict[str, Any]) -> dict[str, Any]:
    """Check a client's answer before it goes into the manifest and to the operator."""
    if op in ("prepare", "start", "stop") and reply.get("id") != cid:
        raise messages.ProtocolError(f"{cid} {op}: the reply names client {str(reply.get('id'))[:64]!r}")
    if op == "start":
        messages.check_int(reply.get("client_ns"), f"{cid} start: client_ns", lo=0)
        if reply.get("offset_ns") is not None:
            messages.check_int(reply.get("offset_ns"), f"{cid} start: offset_ns")
    if op == "prepare" and not reply.get("already"):
        files = reply.get("files")
        if not isinstance(files, list) or not all(isinstance(f, str) for f in files):
            raise messages.ProtocolError(f"{cid} prepare: the reply has no list of files")
        for f in files:
            messages.check_relpath(f)
    return reply

