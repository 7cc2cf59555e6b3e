"""The client's clock thread: offset estimates to the coordinator's clock, and NTP status.

It probes the coordinator's time service in 4-timestamp bursts, keeps the tightest
recent estimate (which places the run's start and stop on this client's clock), refuses
a jump during a run, and writes offset and NTP records into the files. A mixin of
:class:`acq_clients.client.AcqClient`, whose ``__init__`` sets the state used here.
"""

from __future__ import annotations

import logging
import time
from typing import Any

from acq_common import messages
from acq_common.priority import raise_priority
from formats.meta import ClockRecord

from .client_state import ClientState
from .clocksync import ClockSyncError, OffsetEstimate, probe_burst
from .ntpstatus import SLEW_WARN_PPM, ntp_status
from .recorder import jsonable

log = logging.getLogger("handle.client")

# An offset estimate loses this much accuracy a second as it ages (a generous bound of two
# clocks' relative drift), and is kept at most this long against looser new ones.
ESTIMATE_AGING_PPM = 100.0
ESTIMATE_KEEP_NS = 60_000_000_000
# A burst ends early once a probe is among the quickest quarter of the last minute's probes
# (of at least 16): a burst's estimate is its quickest probe, and hundreds of clients probing
# 8 times every few seconds load the coordinator's time service. The estimate in use is only
# replaced by one as tight (ESTIMATE_KEEP_NS), so this costs the cut nothing.
PROBE_ENOUGH_QUANTILE = 0.25
PROBE_ENOUGH_MIN = 16


class ClockKeeping(ClientState):
    """The clock thread of :class:`~acq_clients.client.AcqClient`."""

    def _request_probe(self, phase: str) -> None:
        self._probe_phase = phase
        self._probe_now.set()

    def _clock_loop(self) -> None:
        if self.opt.read_priority:  # a probe's t1 and t4: a thread the host holds back widens every bound
            raise_priority(f"{self.id} clock", quiet=True)
        next_probe = 0.0
        while not self._stop.is_set():
            self._probe_now.wait(max(0.0, next_probe - time.monotonic()))
            if self._stop.is_set():
                return
            phase = self._probe_phase if self._probe_now.is_set() else "run"
            self._probe_now.clear()
            self._probe_phase = "run"
            if phase == "prepare" and self._estimate_fresh():
                # Taken within the probe period: the prepare's record is that estimate. A burst now,
                # from every client while hundreds of devices start, would be the loosest of all
                # and would load the coordinator's time service when the run start needs it most.
                est = self.estimate
            else:
                next_probe = time.monotonic() + self.opt.probe_period_s
                est = self._probe()
            ntp = self._ntp() if phase in ("prepare", "stop") else None
            self._check_slew()
            with self._lock:
                rec = self.recorder
                jump = self._jump(est) if rec is not None else None
                if est is not None and jump is None and self._tighter(est):
                    self.estimate = est
                    self._reschedule()
                if rec is None:
                    continue
                if est is not None:
                    rec.add_clock(self._offset_record(est, phase, jump))
                    self._stop_clock_written |= phase == "stop" and jump is None
                if ntp is not None:
                    if self.clock_slew is not None:  # slewing when the run began or ends
                        ntp = {**ntp, "flag": "slew", "slew_ppm": self.clock_slew["ppm"], "bound_ppm": SLEW_WARN_PPM}
                    rec.add_clock(ClockRecord(kind="ntp", t_ns=self.clock(), phase=phase, fields=ntp,
                                              offset_ns=_ntp_offset(ntp)))

    def _check_slew(self) -> None:
        """Report a clock the kernel slews beyond SLEW_WARN_PPM (status, log, and an NTP record
        flagged ``slew`` in the run's files when it begins and ``slew_end`` when it ends)."""
        k = self.opt.kernel_clock()
        ppm = k.get("slew_ppm") if k.get("available") else None
        slewing = isinstance(ppm, (int, float)) and abs(ppm) > SLEW_WARN_PPM
        was = self.clock_slew is not None
        slew: dict[str, Any] | None = None
        if slewing:
            since = self.clock_slew["since_ns"] if self.clock_slew is not None else self.clock()
            slew = {"ppm": ppm, "since_ns": since, "bound_ppm": SLEW_WARN_PPM,
                    "warning": f"the system clock is slewed by {ppm:+.0f} ppm (beyond {SLEW_WARN_PPM:g}): "
                               "sample times stretch by as much while it lasts"}
        self.clock_slew = slew
        if slewing == was:
            return
        if slew is not None:
            log.error("%s: %s", self.id, slew["warning"])
        else:
            log.warning("%s: the system clock's slew is back within %g ppm (%s ppm)", self.id, SLEW_WARN_PPM, ppm)
        with self._lock:
            if self.recorder is not None:
                self.recorder.add_clock(ClockRecord(kind="ntp", t_ns=self.clock(), phase="run", fields=jsonable(
                    {"kernel": k, "flag": "slew" if slewing else "slew_end", "bound_ppm": SLEW_WARN_PPM})))
        self._status_now.set()

    def _estimate_fresh(self) -> bool:
        """Whether the estimate in use was taken within the last probe period."""
        est = self.estimate
        return est is not None and 0 <= self.clock() - est.t_ns < self.opt.probe_period_s * 1e9

    def _tighter(self, est: OffsetEstimate) -> bool:
        """Whether ``est`` should replace the estimate in use: unless its error bound is wider
        than the one in use, aged by a generous drift bound, for up to a minute.

        A burst taken while the machine is busy (hundreds of devices starting at a prepare)
        has far wider bounds, and would otherwise place the run's cut by the worst estimate.
        Every estimate is still written to the files."""
        prev = self.estimate
        if prev is None:
            return True
        age = est.t_ns - prev.t_ns
        if age > ESTIMATE_KEEP_NS or age < 0:
            return True
        return est.error_ns <= prev.error_ns + age * ESTIMATE_AGING_PPM * 1e-6

    def _jump(self, est: OffsetEstimate | None) -> int | None:
        """During a run: how far ``est`` jumps from the offset in use, when that is beyond the bound."""
        prev = self.estimate
        if est is None or prev is None:
            return None
        jump = est.offset_ns - prev.offset_ns
        if abs(jump) <= self.opt.max_offset_jump_ns + est.error_ns + prev.error_ns:
            return None
        self.clock_jumps += 1
        self.clock_warning = (f"clock offset to the coordinator jumped by {jump / 1e6:+.1f} ms during the run "
                              f"(bound {self.opt.max_offset_jump_ns / 1e6:g} ms): not applied, recorded in the files")
        log.error("%s: %s", self.id, self.clock_warning)
        self._status_now.set()
        return jump

    def _probe(self) -> OffsetEstimate | None:
        unreachable = False
        known = []

        def exchange():
            nonlocal unreachable
            if unreachable:  # one timeout in a burst: the coordinator is away, don't wait for each probe
                return None
            try:
                r = messages.call(self.zsession, self.keys.time, "time", timeout=1.0, id=self.id)
                t2, t3 = messages.check_int(r.get("t2"), "t2", lo=0), messages.check_int(r.get("t3"), "t3", lo=0)
                if not 0 <= t3 - t2 <= 1_000_000_000:
                    raise messages.ProtocolError(f"time reply with t3 - t2 = {t3 - t2} ns")
                known.append(r.get("known"))
                return t2, t3
            except messages.RefusedError as exc:
                unreachable = True
                if not self._coordinator_settled():  # no link to the coordinator, or one just made: no refusal
                    return None
                self._warn_once(f"the coordinator's time service refused this client ({exc}); is {self.id!r} a "
                                "client in the lab's roles.toml, with this client's credential?")
                return None
            except messages.NoReplyError:
                unreachable = True
                return None
            except (messages.RemoteError, messages.ProtocolError) as exc:
                log.warning("%s: time reply ignored: %s", self.id, exc)
                return None
        try:
            est = probe_burst(exchange, self.clock, count=self.opt.probe_count, enough_ns=self._enough_delay(),
                              on_probe=lambda p: self._recent_delays.append((p.t4, p.delay_ns)))
        except ClockSyncError:
            return None
        if known and known[-1] is False and self.connected.is_set() and time.monotonic() - self._since > 5 \
                and self._coordinator_settled():
            self._warn_once(f"the coordinator does not see client {self.id!r}: its declarations are refused. Is "
                            f"{self.id!r} the name of this client's credential, with role client in roles.toml?")
        return est

    def _enough_delay(self) -> int | None:
        """The probe delay that ends a burst early (None: too few probes in the last minute)."""
        recent = self._recent_delays
        while recent and self.clock() - recent[0][0] > ESTIMATE_KEEP_NS:
            recent.popleft()
        if len(recent) < PROBE_ENOUGH_MIN:
            return None
        return sorted(d for _, d in recent)[int(len(recent) * PROBE_ENOUGH_QUANTILE)]

    def _warn_once(self, text: str) -> None:
        if not self._known_warned:
            self._known_warned = True
            log.error("%s: %s", self.id, text)

    def _ntp(self) -> dict[str, Any]:
        try:
            return jsonable(ntp_status(self.opt.ntp_server, port=self.opt.ntp_port, timeout=1.0))
        except Exception as exc:  # status is informative; a failed query is recorded, not fatal
            return {"ok": False, "reason": f"{type(exc).__name__}: {exc}"}

    def _offset_record(self, est: OffsetEstimate, phase: str, jump: int | None = None) -> ClockRecord:
        fields: dict[str, Any] = {"n": est.n}
        if jump is not None:  # flagged: an importer's fit should leave it out
            fields.update(jump_ns=jump, applied=False, flag="offset_jump",
                          bound_ns=self.opt.max_offset_jump_ns)
        return ClockRecord(kind="offset", t_ns=est.t_ns, phase=phase, offset_ns=est.offset_ns,
                           delay_ns=est.delay_ns, error_ns=est.error_ns, fields=fields)



def _ntp_offset(ntp: dict[str, Any]) -> int | None:
    server = ntp.get("server") or {}
    off = server.get("offset_ns")
    return int(off) if isinstance(off, (int, float)) else None
