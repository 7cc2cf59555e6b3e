"""``handle certs ...``: make the lab's CA, certificates, password logins and roles file.

::

    handle certs init lab-certs                         # CA + empty roles.toml
    handle certs server lab-certs --host lab-server     # the coordinator's certificate
    handle certs issue lab-certs glove --role client    # a device client (name = its client id)
    handle certs issue lab-certs alice --role operator
    handle certs user lab-certs screen --role viewer    # or a password login instead of a certificate
    handle certs list lab-certs

Every step says what it wrote; nothing existing is overwritten.
"""

from __future__ import annotations

import argparse
import os


def register(subparsers) -> None:
    from .access import ROLE_HELP, ROLES

    p = subparsers.add_parser("certs", help="make the lab's CA, certificates, password logins and roles file",
                              description="Credentials for a lab: mutual-TLS certificates (the name in the common "
                                          "name) and/or password logins, each with one role (docs/security.md).")
    sub = p.add_subparsers(dest="certs_command", metavar="ACTION", required=True)
    q = sub.add_parser("init", help="make the lab CA (ca.pem, ca.key) and an empty roles.toml",
                       description="Make the lab's certificate authority and an empty roles.toml in DIR. Keep "
                                   "ca.key on this computer only; ca.pem goes to every computer of the lab.")
    q.add_argument("dir", help="the lab's credentials folder")
    q.add_argument("--name", default="handle lab CA", help="the CA's common name")
    q.add_argument("--days", type=int, default=3650, help="validity in days (default 3650)")
    q.set_defaults(func=cmd_init)
    q = sub.add_parser("server", help="issue the coordinator's certificate (TLS server, and its own login)",
                       description="Issue the coordinator's certificate, naming the hosts clients connect to; "
                                   "it is also the login of the server's own session (role coordinator).")
    q.add_argument("dir", help="the lab's credentials folder (with the CA)")
    q.add_argument("--host", action="append", default=[], required=True,
                   help="a host name or address clients connect to (repeatable); localhost is always added")
    q.add_argument("--name", default="coordinator", help="common name (default coordinator)")
    q.add_argument("--days", type=int, default=825, help="validity in days (default 825)")
    q.set_defaults(func=cmd_server)
    roles_help = "; ".join(f"{r}: {ROLE_HELP[r]}" for r in ROLES if r != "coordinator")
    q = sub.add_parser("issue", help="issue a certificate for a client, operator or viewer",
                       description="Issue NAME.pem and NAME.key signed by the lab CA, the name in the common "
                                   "name, and give NAME its role in roles.toml (for mutual TLS).")
    q.add_argument("dir", help="the lab's credentials folder (with the CA)")
    q.add_argument("name", help="the name (a device client's id)")
    q.add_argument("--role", required=True, choices=[r for r in ROLES if r != "coordinator"], help=roles_help)
    q.add_argument("--host", action="append", default=[],
                   help="router: a host name or address its room's clients connect to (repeatable)")
    q.add_argument("--member", action="append", default=[], metavar="NAME",
                   help="router: a name whose sessions connect through it ([rooms] in roles.toml; repeatable)")
    q.add_argument("--days", type=int, default=825, help="validity in days (default 825)")
    q.set_defaults(func=cmd_issue)
    q = sub.add_parser("user", help="add a password login with a role (users.txt, NAME.pw)",
                       description="Add NAME with a random password to users.txt (the server's --dictionary), "
                                   "write NAME.pw for that user, and give NAME its role in roles.toml.")
    q.add_argument("dir", help="the lab's credentials folder")
    q.add_argument("name", help="the user name (a device client's id)")
    # routers tell each other apart by certificate only (a password login is one-sided)
    q.add_argument("--role", required=True, choices=[r for r in ROLES if r not in ("coordinator", "router")],
                   help=roles_help)
    q.set_defaults(func=cmd_user)
    q = sub.add_parser("list", help="show who has which role",
                       description="Print every role of roles.toml with the names that have it.")
    q.add_argument("dir", help="the lab's credentials folder")
    q.set_defaults(func=cmd_list)


def cmd_init(args: argparse.Namespace) -> int:
    from .credentials import init_lab

    out = init_lab(args.dir, name=args.name, days=args.days)
    print(f"lab CA made: {out['ca']} (give to every computer), {out['ca_key']} (keep private, off the network); "
          f"roles in {out['roles']}")
    return 0


def cmd_server(args: argparse.Namespace) -> int:
    from .credentials import issue

    out = issue(args.dir, args.name, "coordinator", hosts=args.host, days=args.days)
    print(f"coordinator certificate issued for {', '.join(args.host)}: {out['cert']}, key {out['key']} "
          f"(for handle server --tls-cert/--tls-key); {args.name} is the coordinator in {out['roles']}")
    return 0


def cmd_issue(args: argparse.Namespace) -> int:
    from acq_common.errors import CredentialError

    from .credentials import issue

    if (args.host or args.member) and args.role != "router":
        raise CredentialError("--host and --member are for --role router")
    out = issue(args.dir, args.name, args.role, hosts=args.host, days=args.days, members=args.member)
    print(f"{args.role} certificate for {args.name}: {out['cert']}, key {out['key']} (copy both and ca.pem to "
          f"that computer; the key only there); role recorded in {out['roles']}")
    return 0


def cmd_user(args: argparse.Namespace) -> int:
    from .credentials import add_user

    out = add_user(args.dir, args.name, args.role)
    print(f"{args.role} login {args.name}: password in {out['password_file']} (give it to that user only, for "
          f"--password-file), line added to {out['users']} (for handle server --dictionary); role in {out['roles']}")
    return 0


def cmd_list(args: argparse.Namespace) -> int:
    from .access import ROLES, Roles

    roles = Roles.load(os.path.join(args.dir, "roles.toml"))
    for role in ROLES:
        print(f"{role:<12} {', '.join(roles.of(role)) or '-'}")
    return 0
