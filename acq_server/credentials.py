"""The lab's credentials: a certificate authority, certificates and passwords, and the roles file.

A lab folder (``handle certs init DIR``) holds::

    DIR/ca.pem  ca.key            the lab CA (keep ca.key off the network)
    DIR/roles.toml                who has which role (acq_server.access)
    DIR/coordinator.pem .key      the server: TLS server certificate, CN "coordinator"
    DIR/<name>.pem .key           a client or operator certificate, CN = <name>
    DIR/users.txt                 user:password lines for the router (password logins)
    DIR/<name>.pw                 one user's password, to hand to that user

Certificates carry the identity in their common name (Zenoh's access control
matches it); a device client's name is its client id. Private keys and
password files are written with mode 0600.
"""

from __future__ import annotations

import datetime
import ipaddress
import os
import secrets
from collections.abc import Sequence

from acq_common import messages
from acq_common.errors import CredentialError

from .access import INTERNAL_USER, Roles

CA_PEM, CA_KEY, ROLES_FILE, USERS_FILE = "ca.pem", "ca.key", "roles.toml", "users.txt"
COORDINATOR = "coordinator"
DEFAULT_DAYS = 825


def _x509():
    from cryptography import x509
    from cryptography.hazmat.primitives import hashes, serialization
    from cryptography.hazmat.primitives.asymmetric import ec
    from cryptography.x509.oid import ExtendedKeyUsageOID, NameOID

    return x509, hashes, serialization, ec, ExtendedKeyUsageOID, NameOID


def _write_private(path: str, data: bytes) -> None:
    fd = os.open(path, os.O_WRONLY | os.O_CREAT | os.O_TRUNC, 0o600)
    with os.fdopen(fd, "wb") as f:
        f.write(data)


def _refuse_existing(*paths: str) -> None:
    there = [p for p in paths if os.path.exists(p)]
    if there:
        raise CredentialError(f"{', '.join(there)} already exist(s); not overwritten (remove it first to re-issue)")


def init_lab(folder: str, *, name: str = "handle lab CA", days: int = 3650) -> dict[str, str]:
    """Make the lab CA and an empty roles file in ``folder``."""
    x509, hashes, serialization, ec, _, NameOID = _x509()
    os.makedirs(folder, exist_ok=True)
    cert_path, key_path = os.path.join(folder, CA_PEM), os.path.join(folder, CA_KEY)
    _refuse_existing(cert_path, key_path)
    key = ec.generate_private_key(ec.SECP256R1())
    subject = x509.Name([x509.NameAttribute(NameOID.COMMON_NAME, name)])
    now = datetime.datetime.now(datetime.timezone.utc)
    cert = (x509.CertificateBuilder().subject_name(subject).issuer_name(subject)
            .public_key(key.public_key()).serial_number(x509.random_serial_number())
            .not_valid_before(now - datetime.timedelta(minutes=5)).not_valid_after(now + datetime.timedelta(days=days))
            .add_extension(x509.BasicConstraints(ca=True, path_length=0), critical=True)
            .add_extension(x509.KeyUsage(digital_signature=True, key_cert_sign=True, crl_sign=True,
                                         content_commitment=False, key_encipherment=False, data_encipherment=False,
                                         key_agreement=False, encipher_only=False, decipher_only=False), critical=True)
            .sign(key, hashes.SHA256()))
    _write_private(key_path, key.private_bytes(serialization.Encoding.PEM, serialization.PrivateFormat.PKCS8,
                                               serialization.NoEncryption()))
    with open(cert_path, "wb") as f:
        f.write(cert.public_bytes(serialization.Encoding.PEM))
    roles_path = os.path.join(folder, ROLES_FILE)
    if not os.path.exists(roles_path):
        Roles().save(roles_path)
    return {"ca": cert_path, "ca_key": key_path, "roles": roles_path}


def _load_ca(folder: str):
    x509, _, serialization, *_ = _x509()
    cert_path, key_path = os.path.join(folder, CA_PEM), os.path.join(folder, CA_KEY)
    try:
        with open(cert_path, "rb") as f:
            ca = x509.load_pem_x509_certificate(f.read())
        with open(key_path, "rb") as f:
            key = serialization.load_pem_private_key(f.read(), password=None)
    except FileNotFoundError as exc:
        raise CredentialError(f"{exc.filename} is missing: make the lab CA first (handle certs init {folder})") from exc
    except ValueError as exc:
        raise CredentialError(f"cannot read the lab CA in {folder}: {exc}") from exc
    return ca, key


def _roles(folder: str) -> tuple[Roles, str]:
    path = os.path.join(folder, ROLES_FILE)
    return (Roles.load(path) if os.path.exists(path) else Roles()), path


def issue(folder: str, name: str, role: str, *, hosts: Sequence[str] = (), days: int = DEFAULT_DAYS,
          members: Sequence[str] = ()) -> dict[str, str]:
    """A certificate with common name ``name`` signed by the lab CA; ``name`` gets ``role``.

    The coordinator's certificate and a room router's also name the ``hosts``
    their clients connect to (and always localhost), and serve for both TLS
    sides: a server's certificate and its login to other routers. A router's
    ``members`` are the names of its room (``[rooms]`` in roles.toml).
    """
    x509, hashes, serialization, ec, EKU, NameOID = _x509()
    messages.check_name(name, "certificate name")
    roles, roles_path = _roles(folder)
    roles.add(name, role)
    if role == "router":
        roles.set_room(name, [*roles.rooms.get(name, []), *members])
    serves = role in ("coordinator", "router")
    ca, ca_key = _load_ca(folder)
    cert_path, key_path = os.path.join(folder, f"{name}.pem"), os.path.join(folder, f"{name}.key")
    _refuse_existing(cert_path, key_path)
    key = ec.generate_private_key(ec.SECP256R1())
    now = datetime.datetime.now(datetime.timezone.utc)
    b = (x509.CertificateBuilder().subject_name(x509.Name([x509.NameAttribute(NameOID.COMMON_NAME, name)]))
         .issuer_name(ca.subject).public_key(key.public_key()).serial_number(x509.random_serial_number())
         .not_valid_before(now - datetime.timedelta(minutes=5)).not_valid_after(now + datetime.timedelta(days=days))
         .add_extension(x509.BasicConstraints(ca=False, path_length=None), critical=True)
         .add_extension(x509.ExtendedKeyUsage([EKU.SERVER_AUTH, EKU.CLIENT_AUTH] if serves
                                              else [EKU.CLIENT_AUTH]), critical=False))
    if serves:
        b = b.add_extension(x509.SubjectAlternativeName(_san(x509, [*hosts, "localhost", "127.0.0.1", "::1"])),
                            critical=False)
    cert = b.sign(ca_key, hashes.SHA256())
    _write_private(key_path, key.private_bytes(serialization.Encoding.PEM, serialization.PrivateFormat.PKCS8,
                                               serialization.NoEncryption()))
    with open(cert_path, "wb") as f:
        f.write(cert.public_bytes(serialization.Encoding.PEM) + ca.public_bytes(serialization.Encoding.PEM))
    roles.save(roles_path)
    return {"cert": cert_path, "key": key_path, "roles": roles_path}


def _san(x509, hosts: list[str]) -> list:
    out, seen = [], set()
    for h in hosts:
        if h in seen:
            continue
        seen.add(h)
        try:
            out.append(x509.IPAddress(ipaddress.ip_address(h)))
        except ValueError:
            out.append(x509.DNSName(h))
    return out


def add_user(folder: str, name: str, role: str, *, password: str | None = None) -> dict[str, str]:
    """A password login ``name`` with ``role``: a line in users.txt and ``<name>.pw`` for its holder."""
    messages.check_name(name, "user name")
    if name == INTERNAL_USER:
        raise CredentialError(f"{INTERNAL_USER} is reserved for the coordinator's own session")
    roles, roles_path = _roles(folder)
    roles.add(name, role)
    os.makedirs(folder, exist_ok=True)
    users_path, pw_path = os.path.join(folder, USERS_FILE), os.path.join(folder, f"{name}.pw")
    lines = read_users(users_path) if os.path.exists(users_path) else {}
    if name in lines:
        raise CredentialError(f"user {name} is already in {users_path}; remove its line to replace it")
    password = password or secrets.token_urlsafe(18)
    if ":" in password or "\n" in password:
        raise CredentialError("a password cannot contain ':' or a line break")
    lines[name] = password
    _write_private(users_path, "".join(f"{u}:{p}\n" for u, p in lines.items()).encode())
    _write_private(pw_path, (password + "\n").encode())
    roles.save(roles_path)
    return {"users": users_path, "password_file": pw_path, "roles": roles_path}


def read_users(path: str) -> dict[str, str]:
    """``user:password`` lines (Zenoh's dictionary file format)."""
    out: dict[str, str] = {}
    try:
        with open(path, encoding="utf-8") as f:
            for n, line in enumerate(f, 1):
                line = line.rstrip("\n")
                if not line.strip():
                    continue
                user, sep, pw = line.partition(":")
                if not sep or not user:
                    raise CredentialError(f"{path}:{n}: expected user:password")
                out[user] = pw
    except OSError as exc:
        raise CredentialError(f"cannot read {path}: {exc.strerror}") from exc
    return out


def common_name(cert_path: str) -> str:
    """The common name of the first certificate in a PEM file."""
    x509, *_, NameOID = _x509()
    try:
        with open(cert_path, "rb") as f:
            cert = x509.load_pem_x509_certificate(f.read())
    except (OSError, ValueError) as exc:
        raise CredentialError(f"cannot read certificate {cert_path}: {exc}") from exc
    names = cert.subject.get_attributes_for_oid(NameOID.COMMON_NAME)
    if not names:
        raise CredentialError(f"certificate {cert_path} has no common name")
    return str(names[0].value)
