"""The coordinator's router with access control: its configuration, and the coordinator's own login to it.

With a roles file the router and the coordinator are two Zenoh sessions in one process:
the router listens and enforces the access control built from the roles file; the
coordinator is a client session of it that logs in with its own credential (a generated
password login, or the server's certificate with mutual TLS) on a loopback endpoint of
its own. Zenoh's access control applies to remote sessions only, so this is what lets
the router make sure that the coordinator, and nobody else, answers ``coord/time`` and
``coord/cmd`` and calls the clients. :class:`AccessReload` re-opens the router with the files
as they are now (SIGHUP).
"""

from __future__ import annotations

import json
import os
import secrets
import time

from acq_common import messages
from acq_common.errors import ConfigError
from acq_common.zenoh_config import ZenohSettings, loopback_port, open_session

from .access import INTERNAL_USER, Roles, acl_config
from .audit import watch_links
from .coordinator_state import CoordinatorState
from .credentials import common_name, read_users


def secure_configs(settings: ZenohSettings, private: str, own_ep: str = "", own_password: str = ""):
    """The router's config (with access control), the coordinator session's, its endpoint and
    its password ("" without password logins).

    ``private`` is a folder only this process reads (mode 0700): a password login for the
    coordinator is generated into its users file there. A reload passes the endpoint and
    password of the first call, so that the coordinator's session reconnects as it was."""
    s = settings
    own_ep = own_ep or f"{'tls' if s.tls_mtls else 'tcp'}/127.0.0.1:{loopback_port()}"
    own = ZenohSettings(connect=[own_ep], prefix=s.prefix, lease_ms=s.lease_ms)
    router = s.router_config()
    router.insert_json5("listen/endpoints", json.dumps([*(s.listen or [messages.DEFAULT_LISTEN]), own_ep]))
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
        own.user, own.password = INTERNAL_USER, own_password or secrets.token_urlsafe(24)
        path = os.path.join(private, "users.txt")
        fd = os.open(path, os.O_WRONLY | os.O_CREAT | os.O_TRUNC, 0o600)
        with os.fdopen(fd, "w", encoding="utf-8") as f:
            f.write("".join(f"{u}:{p}\n" for u, p in {**lines, INTERNAL_USER: own.password}.items()))
        router.insert_json5("transport/auth/usrpwd/dictionary_file", json.dumps(path))
        users.append(INTERNAL_USER)
    if s.roles_file:
        acl = acl_config(Roles.load(s.roles_file), s.prefix, coordinator_users=users, coordinator_cns=cns)
        router.insert_json5("access_control", json.dumps(acl))
    return router, own.client_config(wait=False), own_ep, own.password or ""


class AccessReload(CoordinatorState):
    """The coordinator's reload of its access-control files (SIGHUP to ``handle server``)."""

    def reload_access(self) -> float:
        """Read the roles and password files again and re-open the router with them (Zenoh cannot
        change a running router's access control): every session reconnects, and a name taken out
        is refused from then on. Runs go on (the clients record through it). Returns the seconds
        the router was down; a file that does not load raises and the running router is kept."""
        if self.router is None or self.router is self.z or self._private is None:
            raise ConfigError("no access control to reload: the server runs without --roles")
        router_conf, _, _, _ = secure_configs(self.settings, self._private, self._own_ep, self._own_password)
        t0 = time.monotonic()
        self.router.close()
        self.router = open_session(router_conf, "coordinator: cannot re-open the router")
        took = time.monotonic() - t0
        self._links = watch_links(self.router, self.audit)
        self.audit.write("access_reloaded", roles=self.settings.roles_file, router_down_ms=round(took * 1e3, 1))
        return took
