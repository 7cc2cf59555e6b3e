"""Zenoh session configuration for the coordinator (router), clients and operator tools.

One :class:`ZenohSettings` holds what a lab sets: endpoints, key prefix, TLS
files and user/password. It comes from the ``[zenoh]`` table of ``lab.toml``
or ``client.toml`` and from command-line options (options win)::

    [zenoh]
    listen = ["tls/0.0.0.0:7447"]       # coordinator
    connect = ["tls/lab-server:7447"]   # clients and operator tools
    prefix = "handle"
    [zenoh.tls]
    certificate = "certs/server.pem"    # router: its certificate chain (clients: theirs, for mTLS)
    private_key = "certs/server.key"    # router: its key (clients: theirs, for mTLS)
    root_ca = "certs/ca.pem"            # clients: the CA that signed the router
    [zenoh.auth]
    user = "lab"                        # clients
    password = "secret"
    dictionary_file = "users.txt"       # router: lines of user:password
    roles = "roles.toml"                # router: who may do what (access control)

Relative paths are taken relative to the TOML file. Multicast scouting is
always off: labs give explicit endpoints. Without credentials the default
listen endpoint is loopback only (see :func:`exposure`).

Where the coordinator is, for operator commands and clients, in order:
``--connect``, then the environment variable ``HANDLE_CONNECT`` (endpoints
separated by commas), then ``connect`` of the ``[zenoh]`` table of
``--config`` (or of the file ``HANDLE_CONFIG`` names; the coordinator's own
``lab.toml`` also does: its ``listen`` endpoints, a wildcard address read as
loopback), then ``tcp/127.0.0.1:7447``. :attr:`ZenohSettings.connect_source` says which.
"""

from __future__ import annotations

import argparse
import ipaddress
import json
import os
import re
import socket
import tomllib
from dataclasses import dataclass, field
from typing import Any

from acq_common.errors import ConfigError

from .messages import DEFAULT_CONNECT, DEFAULT_LISTEN, DEFAULT_PREFIX

CONNECT_ENV = "HANDLE_CONNECT"
CONFIG_ENV = "HANDLE_CONFIG"
ENDPOINT_RE = re.compile(r"[a-z][a-z0-9-]*/\S+")  # PROTOCOL/ADDRESS; Zenoh checks the rest
_RUST_SOURCE = re.compile(r"\s+at\s+\S+\.rs:\d+\.?")


@dataclass
class ZenohSettings:
    """Endpoints, prefix and security settings of one Zenoh session."""

    listen: list[str] = field(default_factory=list)
    connect: list[str] = field(default_factory=list)
    prefix: str = DEFAULT_PREFIX
    tls_certificate: str | None = None
    tls_private_key: str | None = None
    tls_root_ca: str | None = None
    tls_mtls: bool = False
    user: str | None = None
    password: str | None = None
    dictionary_file: str | None = None
    roles_file: str | None = None  # router: the lab's roles.toml (access control)
    lease_ms: int | None = None
    extra: dict[str, Any] = field(default_factory=dict)  # raw zenoh config keys -> values
    connect_source: str = ""  # where ``connect`` came from, for messages ("" = the default)

    def where(self) -> str:
        """The coordinator's endpoints and where they were set, for messages."""
        ends = ", ".join(self.connect or [DEFAULT_CONNECT])
        return f"{ends} ({self.connect_source or 'the default; set HANDLE_CONNECT or --connect'})"

    # -- building zenoh configs ----------------------------------------------
    @property
    def authenticated(self) -> bool:
        """Whether the router checks who connects (password logins or client certificates)."""
        return bool(self.dictionary_file or self.tls_mtls)

    def router_config(self):
        """A router-mode config listening on ``listen`` (default loopback only, tcp/127.0.0.1:7447)."""
        conf = self._base("router")
        _put(conf, "listen/endpoints", self.listen or [DEFAULT_LISTEN])
        _put(conf, "connect/endpoints", self.connect)
        if self.connect:  # a room router peering with others: keep trying until they are up, and after a cut
            _put(conf, "connect/retry", {"period_init_ms": 100, "period_max_ms": 1000, "period_increase_factor": 2})
        return conf

    def client_config(self, *, wait: bool = True):
        """A client-mode config; with ``wait`` it retries until the router is up."""
        conf = self._base("client")
        _put(conf, "connect/endpoints", self.connect or [DEFAULT_CONNECT])
        _put(conf, "listen/endpoints", [])
        # The retry policy also governs reconnecting after a lost link: cap it at 1 s so a
        # client is back within about a second of the network returning.
        _put(conf, "connect/retry", {"period_init_ms": 100, "period_max_ms": 1000, "period_increase_factor": 2})
        if wait:
            _put(conf, "connect/timeout_ms", -1)
        return conf

    def _base(self, mode: str):
        import zenoh

        conf = zenoh.Config()
        _put(conf, "mode", mode)
        _put(conf, "scouting/multicast/enabled", False)
        _put(conf, "scouting/gossip/enabled", mode != "client")
        # Shared memory only ever joins processes on one machine, and every process would keep
        # a 16 MB pool for it; worse, a process keeps the pools of local peers mapped after they
        # have gone (the lab process of a replay grew by ~90 MB a replay). `extra` can turn it on.
        _put(conf, "transport/shared_memory/enabled", False)
        if self.tls_certificate or self.tls_private_key:
            side = "listen" if mode == "router" else "connect"  # a client's own certificate is for mTLS
            _put(conf, f"transport/link/tls/{side}_certificate", _existing(self.tls_certificate, "TLS certificate"))
            _put(conf, f"transport/link/tls/{side}_private_key", _existing(self.tls_private_key, "TLS private key"))
        if self.tls_root_ca:
            _put(conf, "transport/link/tls/root_ca_certificate", _existing(self.tls_root_ca, "TLS root CA"))
        if self.tls_mtls:
            _put(conf, "transport/link/tls/enable_mtls", True)
        if self.user or self.password:
            if not (self.user and self.password):
                raise ConfigError("user/password authentication needs both a user and a password")
            _put(conf, "transport/auth/usrpwd/user", self.user)
            _put(conf, "transport/auth/usrpwd/password", self.password)
        if self.dictionary_file:
            _put(conf, "transport/auth/usrpwd/dictionary_file", _existing(self.dictionary_file, "user dictionary"))
        if self.lease_ms:
            _put(conf, "transport/link/tx/lease", int(self.lease_ms))
        for key, value in self.extra.items():
            _put(conf, key, value)
        return conf

    # -- sources -------------------------------------------------------------
    @classmethod
    def from_table(cls, table: dict[str, Any], base_dir: str = ".") -> "ZenohSettings":
        """Settings from a ``[zenoh]`` TOML table (paths relative to ``base_dir``)."""
        tls = table.get("tls", {})
        auth = table.get("auth", {})
        known = {"listen", "connect", "prefix", "tls", "auth", "lease_ms", "extra"}
        unknown = set(table) - known
        if unknown:
            raise ConfigError(f"unknown keys in [zenoh]: {', '.join(sorted(unknown))}")

        def path(v):
            return None if v is None else os.path.normpath(os.path.join(base_dir, os.path.expanduser(str(v))))

        connect = _str_list(table.get("connect", []), "zenoh.connect")
        return cls(
            connect_source="[zenoh] connect of the config" if connect else "",
            listen=_str_list(table.get("listen", []), "zenoh.listen"),
            connect=connect,
            prefix=str(table.get("prefix", DEFAULT_PREFIX)),
            tls_certificate=path(tls.get("certificate")),
            tls_private_key=path(tls.get("private_key")),
            tls_root_ca=path(tls.get("root_ca")),
            tls_mtls=bool(tls.get("mtls", False)),
            user=auth.get("user"),
            password=auth.get("password"),
            dictionary_file=path(auth.get("dictionary_file")),
            roles_file=path(auth.get("roles")),
            lease_ms=table.get("lease_ms"),
            extra=dict(table.get("extra", {})),
        )

    def apply_args(self, args: argparse.Namespace) -> "ZenohSettings":
        """Override with command-line options that were given (and ``HANDLE_CONNECT``
        for a command that has ``--connect``)."""
        if getattr(args, "listen", None):
            self.listen = list(args.listen)
        if getattr(args, "connect", None):
            self.connect, self.connect_source = list(args.connect), "--connect"
        elif hasattr(args, "connect") and os.environ.get(CONNECT_ENV, "").strip():
            self.connect = [e.strip() for e in os.environ[CONNECT_ENV].split(",") if e.strip()]
            self.connect_source = CONNECT_ENV
        elif hasattr(args, "connect") and not self.connect and self.listen:
            # the coordinator's own lab.toml: reach it where it listens, from this machine
            self.connect = [_reachable(e) for e in self.listen]
            self.connect_source = "[zenoh] listen of the config"
            self.listen = []
        for ends, what in ((self.listen, "listen"), (self.connect, self.connect_source or "connect")):
            for e in ends:
                check_endpoint(e, what)
        for opt, attr in (
            ("prefix", "prefix"), ("tls_cert", "tls_certificate"), ("tls_key", "tls_private_key"),
            ("tls_ca", "tls_root_ca"), ("user", "user"), ("dictionary", "dictionary_file"),
            ("roles", "roles_file"),
        ):
            value = getattr(args, opt, None)
            if value is not None:
                setattr(self, attr, value)
        if getattr(args, "mtls", None):
            self.tls_mtls = True
        pw_file = getattr(args, "password_file", None)
        if pw_file:
            try:
                with open(pw_file, encoding="utf-8") as f:
                    self.password = f.read().strip()
            except OSError as exc:
                raise ConfigError(f"cannot read password file {pw_file}: {exc.strerror}") from exc
        elif os.environ.get("HANDLE_PASSWORD") and self.user:
            self.password = os.environ["HANDLE_PASSWORD"]
        return self


def _reachable(listen: str) -> str:
    """A listen endpoint as this machine connects to it: a wildcard address becomes loopback."""
    proto, _, rest = listen.partition("/")
    host, sep, port = rest.rpartition(":")
    if host in ("0.0.0.0", ""):
        host = "127.0.0.1"
    elif host in ("[::]", "::"):
        host = "[::1]"
    return f"{proto}/{host}{sep}{port}"


def check_endpoint(endpoint: str, source: str) -> str:
    """``endpoint`` if it reads PROTOCOL/HOST:PORT, else a :class:`ConfigError` saying how to write it."""
    if not ENDPOINT_RE.fullmatch(endpoint):
        raise ConfigError(f"endpoint {endpoint!r} (from {source}) is not an endpoint: write PROTOCOL/HOST:PORT, "
                          "e.g. tcp/lab-server:7447 or tls/lab-server:7447")
    return endpoint


def config_path(args: argparse.Namespace) -> str | None:
    """The TOML file of a command: ``--config``, else the file ``HANDLE_CONFIG`` names, else none."""
    return getattr(args, "config", None) or os.environ.get(CONFIG_ENV) or None


def load_config(args: argparse.Namespace) -> tuple[dict[str, Any], str]:
    """The command's TOML config (see :func:`config_path`; ``{}`` without one) and the folder
    its relative paths are taken from."""
    path = config_path(args)
    if not path:
        return {}, "."
    return load_toml(path), os.path.dirname(os.path.abspath(path))


def zenoh_reason(exc: BaseException) -> str:
    """A Zenoh error's text in the project's words, without the Rust source locations it carries."""
    text = _RUST_SOURCE.sub("", str(exc)).strip()
    if text.startswith("Unable to connect to any of"):
        return "nothing accepted the connection" + (" (timed out)" if "Timeout" in text else "")
    return text


def load_toml(path: str | os.PathLike) -> dict[str, Any]:
    """Read a TOML configuration file with a clear error."""
    try:
        with open(path, "rb") as f:
            return tomllib.load(f)
    except OSError as exc:
        raise ConfigError(f"cannot read config {os.fspath(path)}: {exc.strerror}") from exc
    except tomllib.TOMLDecodeError as exc:
        raise ConfigError(f"config {os.fspath(path)} is not valid TOML: {exc}") from exc


def settings_from(args: argparse.Namespace, config: dict[str, Any] | None = None, base_dir: str = ".") -> ZenohSettings:
    """Settings from a loaded config's ``[zenoh]`` table overridden by CLI options."""
    table = (config or {}).get("zenoh", {})
    return ZenohSettings.from_table(table, base_dir).apply_args(args)


def add_zenoh_args(parser: argparse.ArgumentParser, *, server: bool = False) -> None:
    """The endpoint, TLS and authentication options shared by every networked command."""
    g = parser.add_argument_group("network")
    if server:
        g.add_argument("--listen", action="append", metavar="ENDPOINT",
                       help=f"Zenoh endpoint to listen on (repeatable; default {DEFAULT_LISTEN})")
    else:
        g.add_argument("--connect", action="append", metavar="ENDPOINT",
                       help=f"coordinator endpoint, e.g. tcp/lab-server:7447 (repeatable; default: "
                            f"${CONNECT_ENV}, else [zenoh] connect of the config, else {DEFAULT_CONNECT})")
    g.add_argument("--prefix", help=f"key prefix (default {DEFAULT_PREFIX})")
    if server:
        g.add_argument("--tls-cert", metavar="PEM", help="TLS certificate chain of the coordinator")
        g.add_argument("--tls-key", metavar="PEM", help="TLS private key of the coordinator")
        g.add_argument("--dictionary", metavar="FILE", help="user:password lines accepted by the coordinator")
        g.add_argument("--tls-ca", metavar="PEM", help="CA that signed the clients' certificates (with --mtls)")
        g.add_argument("--roles", metavar="TOML", help="roles.toml: who may do what (turns on access control; "
                       "needs --dictionary and/or --mtls)")
        g.add_argument("--insecure-open-network", action="store_true",
                       help="DANGEROUS: listen beyond loopback although anyone who reaches the port may start, "
                            "stop and read every run (no credentials or no roles)")
    else:
        g.add_argument("--tls-ca", metavar="PEM", help="CA certificate that signed the coordinator's TLS certificate")
        g.add_argument("--tls-cert", metavar="PEM", help="this side's TLS certificate (with --mtls)")
        g.add_argument("--tls-key", metavar="PEM", help="this side's TLS private key (with --mtls)")
    g.add_argument("--mtls", action="store_true", default=None, help="mutual TLS: both sides show a certificate")
    g.add_argument("--user", help="user name for user/password authentication")
    g.add_argument("--password-file", metavar="FILE",
                   help="file holding the password (or set HANDLE_PASSWORD)")


def open_session(conf, what: str, endpoints: list[str] | None = None):
    """``zenoh.open`` with a clear error message (saying whether credentials were the problem)."""
    import zenoh

    try:
        return zenoh.open(conf)
    except zenoh.ZError as exc:
        raise ConfigError(f"{what}: {explain_refusal(endpoints or [], exc)}") from exc


def explain_refusal(endpoints: list[str], exc: Exception) -> str:
    """Why a session did not open, in the lab's words.

    Zenoh only says "Unable to connect". If the endpoint's port accepts a TCP
    connection, something listens there and refused the Zenoh handshake: the
    credentials (password, certificate) or the TLS settings were the problem.
    """
    reason = zenoh_reason(exc)
    reachable = [ep for ep in endpoints if tcp_reachable(ep)]
    if reachable:
        return (f"{', '.join(reachable)} is up but refused this session: the credentials were not accepted "
                "(wrong or missing user/password, or no certificate of the lab CA for mutual TLS), or the TLS "
                f"settings do not match (CA file, tls/ vs tcp/). Zenoh said: {reason}")
    if reason.startswith("nothing accepted the connection"):
        return ("nothing accepted the connection. Check that 'handle server' runs on that machine and "
                "listens on that port, that this machine reaches it (address, firewall), and that the protocol "
                "(tcp/tls) and the TLS files and credentials are the lab's; RUST_LOG=zenoh=debug shows more")
    return (f"cannot open the Zenoh session: {reason} (check the endpoint, TLS files and credentials; "
            "RUST_LOG=zenoh=debug shows why)")


def endpoint_host_port(ep: str) -> tuple[str, str, int] | None:
    """``tcp/host:port[?..][#..]`` -> (protocol, host, port), or None for another form."""
    proto, sep, rest = ep.partition("/")
    if not sep:
        return None
    addr = rest.split("?", 1)[0].split("#", 1)[0]
    host, sep, port = addr.rpartition(":")
    if not sep or not port.isdigit():
        return None
    return proto, host.strip("[]"), int(port)


def tcp_reachable(ep: str, timeout: float = 1.0) -> bool:
    """Whether a TCP connection to a tcp/ or tls/ endpoint is accepted."""
    hp = endpoint_host_port(ep)
    if hp is None or hp[0] not in ("tcp", "tls"):
        return False
    try:
        with socket.create_connection((hp[1], hp[2]), timeout=timeout):
            return True
    except OSError:
        return False


def loopback_port() -> int:
    """A TCP port on 127.0.0.1 that was free a moment ago."""
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def is_loopback(ep: str) -> bool:
    """Whether an endpoint listens on a loopback address only."""
    hp = endpoint_host_port(ep)
    if hp is None:
        return False
    if hp[1] == "localhost":
        return True
    try:
        return ipaddress.ip_address(hp[1]).is_loopback
    except ValueError:
        return False


def exposure(settings: ZenohSettings, *, insecure_open_network: bool = False, need_roles: bool = True) -> str | None:
    """Refuse an unprotected router beyond loopback; return the warning when it is explicitly allowed.

    Beyond loopback a router needs authentication (password logins or mutual
    TLS) and a roles file; otherwise anyone who reaches the port could start,
    stop and read every run and forge the time reference. A room router
    (``need_roles=False``) needs authentication; its roles file is optional (with one it
    enforces the lab's roles on its room, docs/topology.md).
    """
    if settings.roles_file and not settings.authenticated:
        raise ConfigError("a roles file needs authentication to tell the roles apart: give --dictionary "
                          "(password logins) and/or --mtls with --tls-ca (client certificates)")
    listen = settings.listen or [DEFAULT_LISTEN]
    open_eps = [ep for ep in listen if not is_loopback(ep)]
    if not open_eps or (settings.authenticated and (settings.roles_file or not need_roles)):
        return None
    missing = "authentication" if not settings.authenticated else "a roles file (--roles)"
    text = (f"listening on {', '.join(open_eps)} without {missing}: anyone who reaches this port can start, stop "
            "and abort runs, read every recording and forge the time reference")
    if not insecure_open_network:
        raise ConfigError(f"refusing to listen on {', '.join(open_eps)} without {missing}. Set up the lab's "
                          "credentials (handle certs ...; README, 'Running a real lab'), listen on loopback only, "
                          "or pass --insecure-open-network to accept that " + text.split(": ", 1)[1])
    return "INSECURE: " + text


def _put(conf, key: str, value: Any) -> None:
    try:
        conf.insert_json5(key, json.dumps(value))
    except Exception as exc:  # zenoh raises its own error type with the reason
        raise ConfigError(f"zenoh config {key} = {value!r}: {zenoh_reason(exc)}") from exc


def _existing(path: str | None, what: str) -> str:
    if not path or not os.path.isfile(path):
        raise ConfigError(f"{what} file {path!r} does not exist")
    return path


def _str_list(value: Any, what: str) -> list[str]:
    if isinstance(value, str):
        return [value]
    if not isinstance(value, list) or not all(isinstance(v, str) for v in value):
        raise ConfigError(f"{what} must be a list of endpoint strings")
    return list(value)
