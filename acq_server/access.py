"""Who may do what on the lab network: roles, and the router's access control built from them.

The lab's ``roles.toml`` names every identity (a certificate common name or a
user of the password file, the same name for both) and its one role::

    [roles]
    coordinator = ["coordinator"]     # the server's own certificate / login
    operator = ["alice"]              # run commands, collect, watch
    viewer = ["wall-screen"]          # status and live data, read-only
    client = ["glove", "cube"]        # a device client: the name is its client id
    router = ["room-a"]               # a room router (its certificate), see [rooms]

    [rooms]
    room-a = ["glove", "bob"]         # what room-a's link may carry: what these names may do

:func:`acl_config` turns that into Zenoh's ``access_control`` section with
``default_permission: "deny"``: every message type a role needs is allowed,
ingress and egress, on the keys it needs, and nothing else. Zenoh applies it
on the router to every remote session, so the limits hold whatever program a
holder of a credential runs:

- the coordinator alone may answer ``coord/time``, ``coord/cmd`` and
  ``coord/status``, and call the clients;
- client ``X`` may declare only ``clients/X`` (token, ``cmd`` and ``files``
  queryables, ``status`` and ``live`` publications) and ask the time; the
  queries it receives (commands, file reads) come from the coordinator alone,
  so file contents go to nobody else;
- an operator may query ``coord/cmd`` and ``coord/status``, watch status and
  live data and publish under ``explore/``; a viewer only ``coord/status`` and
  watching;
- a room router's link carries what the names of its room (``[rooms]``) may
  do, no more: the same rules, applied to the router's certificate. Every
  router (the coordinator's and each room's) enforces the whole file on the
  sessions it admits, so a name has the same rights wherever it connects.

A refused message is dropped silently by Zenoh (no error reaches the
sender); :mod:`acq_common.messages` turns the resulting "no reply at once"
into an error that names access control.
"""

from __future__ import annotations

import os
import tomllib
from collections.abc import Sequence
from dataclasses import dataclass, field
from typing import Any

from acq_common import messages
from acq_common.errors import AccessError

ROLES = ("coordinator", "operator", "viewer", "client", "router")
ROLE_HELP = {
    "coordinator": "the server's own session: answers coord/*, calls the clients",
    "operator": "runs commands (run start/stop/note, collect), sees status and live data",
    "viewer": "sees status and live data, changes nothing",
    "client": "a device client: only its own clients/<id>/** keys, the name is its id",
    "router": "a room router: its link carries what the names of its room may do ([rooms] in roles.toml)",
}
INTERNAL_USER = "handle-coordinator"  # the login a server makes for its own session
ALL_MESSAGES = ("put", "delete", "declare_subscriber", "query", "declare_queryable", "reply",
                "liveliness_token", "declare_liveliness_subscriber", "liveliness_query")


@dataclass
class Roles:
    """Identity name -> role, as kept in ``roles.toml``."""

    names: dict[str, str] = field(default_factory=dict)
    rooms: dict[str, list[str]] = field(default_factory=dict)  # router name -> the names behind it

    @classmethod
    def load(cls, path: str | os.PathLike) -> "Roles":
        """Read and check a roles file (every name safe, one role a name)."""
        try:
            with open(path, "rb") as f:
                doc = tomllib.load(f)
        except OSError as exc:
            raise AccessError(f"cannot read roles file {os.fspath(path)}: {exc.strerror}") from exc
        except tomllib.TOMLDecodeError as exc:
            raise AccessError(f"roles file {os.fspath(path)} is not valid TOML: {exc}") from exc
        table = doc.get("roles")
        if not isinstance(table, dict):
            raise AccessError(f"roles file {os.fspath(path)} has no [roles] table")
        roles = cls()
        for role, names in table.items():
            if not isinstance(names, list):
                raise AccessError(f"roles file {os.fspath(path)}: {role} must be a list of names")
            for name in names:
                roles.add(name, role)
        rooms = doc.get("rooms", {})
        if not isinstance(rooms, dict):
            raise AccessError(f"roles file {os.fspath(path)}: [rooms] must be a table of router = [names]")
        for router, members in rooms.items():
            if not isinstance(members, list):
                raise AccessError(f"roles file {os.fspath(path)}: rooms.{router} must be a list of names")
            roles.set_room(router, members)
        return roles

    def set_room(self, router: str, members: list[str]) -> None:
        """The names whose rights the link of router ``router`` carries."""
        if self.names.get(router) != "router":
            raise AccessError(f"[rooms] {router!r} is not a router in [roles] (router = [...])")
        for m in members:
            role = self.names.get(m)
            if role is None:
                raise AccessError(f"[rooms] {router}: {m!r} has no role in [roles]")
            if role in ("coordinator", "router"):
                raise AccessError(f"[rooms] {router}: {m!r} is a {role}; a room holds clients, operators and viewers")
        self.rooms[router] = sorted(set(members))

    def add(self, name: str, role: str) -> None:
        """Give ``name`` a role; a name has one role, and every name is a safe key chunk."""
        if role not in ROLES:
            raise AccessError(f"unknown role {role!r} (one of {', '.join(ROLES)})")
        try:
            messages.check_name(name, f"{role} name")
        except messages.ProtocolError as exc:
            raise AccessError(str(exc)) from exc
        if name == INTERNAL_USER and role != "coordinator":
            raise AccessError(f"{INTERNAL_USER} is reserved for the coordinator")
        had = self.names.get(name)
        if had is not None and had != role:
            raise AccessError(f"{name!r} is already a {had}; a name has one role")
        self.names[name] = role

    def of(self, role: str) -> list[str]:
        return sorted(n for n, r in self.names.items() if r == role)

    def dumps(self) -> str:
        lines = ["# Who may do what on the lab network (see docs/security.md).",
                 "# Names are certificate common names and/or users of the password file.", "[roles]"]
        for role in ROLES:
            lines.append(f"{role} = {_toml_list(self.of(role))}  # {ROLE_HELP[role]}")
        lines += ["", "# A room router's link carries what these names may do (docs/topology.md).", "[rooms]"]
        lines += [f'"{r}" = {_toml_list(m)}' for r, m in sorted(self.rooms.items())]
        return "\n".join(lines) + "\n"

    def save(self, path: str | os.PathLike) -> None:
        tmp = f"{os.fspath(path)}.tmp"
        with open(tmp, "w", encoding="utf-8") as f:
            f.write(self.dumps())
        os.replace(tmp, path)


def _toml_list(names: list[str]) -> str:
    return "[" + ", ".join(f'"{n}"' for n in names) + "]"


def _rule(rid: str, messages: list[str] | tuple[str, ...], keys: list[str], flows=("ingress", "egress")) -> dict:
    return {"id": rid, "messages": list(messages), "flows": list(flows), "permission": "allow", "key_exprs": keys}


def role_rules(role: str, prefix: str, name: str = "") -> list[dict[str, Any]]:
    """The allow rules of one role (``name`` is the client id for ``client``)."""
    k = messages.Keys(prefix)
    explore = f"{prefix}/explore/**"  # outputs of `handle explore live`
    watch = [k.status_any, k.live_any(), explore]
    if role == "coordinator":
        return [_rule("coordinator", ALL_MESSAGES, [f"{prefix}/**"])]
    if role in ("operator", "viewer"):
        asks = [k.coord_status] + ([k.coord_cmd] if role == "operator" else [])
        rules = [
            _rule(f"{role}-ask", ["query"], asks, ["ingress"]),
            _rule(f"{role}-answers", ["reply"], asks, ["egress"]),
            _rule(f"{role}-watch", ["declare_subscriber"], watch, ["ingress"]),
            _rule(f"{role}-watched", ["put"], watch, ["egress"]),
            # who is connected (the console shows presence): the clients' liveliness tokens
            _rule(f"{role}-presence", ["declare_liveliness_subscriber", "liveliness_query"], [k.clients_any],
                  ["ingress"]),
            _rule(f"{role}-present", ["liveliness_token", "reply"], [k.clients_any], ["egress"]),
        ]
        if role == "operator":  # an operator's program may publish exploration results
            rules += [_rule("operator-explore", ["put"], [explore], ["ingress"]),
                      _rule("operator-explore-readers", ["declare_subscriber"], [explore], ["egress"])]
        return rules
    if role == "client":
        own = [k.client_cmd(name), k.client_files(name)]
        return [
            _rule(f"client-{name}-token", ["liveliness_token"], [k.client(name)], ["ingress"]),
            _rule(f"client-{name}-serve", ["declare_queryable", "reply"], own, ["ingress"]),
            _rule(f"client-{name}-served", ["query"], own, ["egress"]),
            _rule(f"client-{name}-publish", ["put"], [k.client_status(name), k.live_any(name)], ["ingress"]),
            _rule(f"client-{name}-readers", ["declare_subscriber"], watch, ["egress"]),
            _rule(f"client-{name}-time", ["query"], [k.time], ["ingress"]),
            _rule(f"client-{name}-time-reply", ["reply"], [k.time], ["egress"]),
        ]
    raise AccessError(f"unknown role {role!r}")


def _routed_rules(rules: list[dict]) -> dict[str, dict]:
    """For a router link: what its room's sessions may query, the router must be told is answered.

    A client session sends its queries to its router whatever it knows; a router forwards
    them only towards a queryable it was told of, so the link to a room router also
    carries the declarations of the queryables its room may ask (and nothing else).
    """
    out = {}
    for r in rules:
        if "query" in r["messages"] and "ingress" in r["flows"]:
            out[r["id"]] = _rule(f"{r['id']}-routed", ["declare_queryable"], r["key_exprs"], ["egress"])
    return out


def acl_config(roles: Roles, prefix: str, *, coordinator_users: Sequence[str] = (),
               coordinator_cns: Sequence[str] = ()) -> dict[str, Any]:
    """Zenoh's ``access_control`` section for these roles (default deny, both directions).

    ``coordinator_users`` / ``coordinator_cns`` are the logins and certificate
    names of the server's own session, added to the coordinator role.
    """
    rules: list[dict] = []
    subjects: list[dict] = []
    policies: list[dict] = []
    members: dict[tuple[str, str], list[str]] = {}  # (role, client id) -> names
    for name, role in roles.names.items():
        members.setdefault((role, name if role == "client" else ""), []).append(name)
    members.setdefault(("coordinator", ""), [])  # the server's own session is always one
    rule_ids: dict[str, list[str]] = {}  # name -> the ids of its role's rules (for its room's router)
    for (role, cid), names in sorted(members.items()):
        tag = f"{role}-{cid}" if cid else role
        rr = [] if role == "router" else role_rules(role, prefix, cid)
        rules += rr
        rule_ids.update({n: [r["id"] for r in rr] for n in names})
        if role == "router":
            continue
        users = sorted(set(names) | (set(coordinator_users) if role == "coordinator" else set()))
        cns = sorted(set(names) | (set(coordinator_cns) if role == "coordinator" else set()))
        ids = []
        if users:  # within a subject the attributes are AND-ed: one subject per kind of identity
            subjects.append({"id": f"{tag}-users", "usernames": users})
            ids.append(f"{tag}-users")
        if cns:
            subjects.append({"id": f"{tag}-certs", "cert_common_names": cns})
            ids.append(f"{tag}-certs")
        if ids:
            policies.append({"id": f"{tag}-policy", "rules": [r["id"] for r in rr], "subjects": ids})
    routed = _routed_rules(rules)
    rules += routed.values()
    for router in roles.of("router"):  # certificates only: a router link is told apart by its certificate
        carried = sorted({rid for m in roles.rooms.get(router, []) for rid in rule_ids.get(m, [])})
        carried += sorted(routed[r]["id"] for r in carried if r in routed)
        if carried:
            subjects.append({"id": f"router-{router}-certs", "cert_common_names": [router]})
            policies.append({"id": f"router-{router}-policy", "rules": carried, "subjects": [f"router-{router}-certs"]})
    return {"enabled": True, "default_permission": "deny", "rules": rules, "subjects": subjects,
            "policies": policies}
