"""``fedserver certs ...`` and ``fedserver robots ...``: provisioning a fleet's credentials.

    fedserver certs init [DIR] [--host NAME ...]     a CA and the server certificate (mTLS)
    fedserver certs robot ID [--dir DIR] [--operator]  one robot's certificate
    fedserver robots add ID [--state-dir S] [--operator] [--token-file F]   a token (printed)
    fedserver robots revoke ID [--state-dir S]       refuse ID's credentials (no restart)
    fedserver robots list [--state-dir S]

``robots`` works on the state directory of a running server: changes take effect within a
second. Only ``add`` creates a state directory; ``revoke`` and ``list`` refuse a path that
holds none (a mistyped ``--state-dir``). Tokens are printed once and stored only as a hash;
a lost token is replaced by adding the robot again (the old token stops working).
"""

from __future__ import annotations

import argparse
import os
import sys
import time
from pathlib import Path

from fedserver.auth import CredentialDB

COMMANDS = ("certs", "robots")


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="fedserver", description="Provision fleet credentials.")
    sub = p.add_subparsers(dest="group", required=True)

    certs = sub.add_parser("certs", help="a private CA and TLS certificates (mTLS fleets)")
    csub = certs.add_subparsers(dest="action", required=True)
    init = csub.add_parser("init", help="create the CA and the server certificate")
    init.add_argument("dir", nargs="?", type=Path, default=Path("certs"), help="(default certs)")
    init.add_argument(
        "--host",
        action="append",
        default=[],
        help="a DNS name or IP the robots reach the server by (repeatable; replaces the "
        "default: localhost, 127.0.0.1, ::1 and this host's name; a robot's [server] address "
        "must use one of them)",
    )
    init.add_argument("--force", action="store_true", help="replace an existing CA")
    robot = csub.add_parser("robot", help="issue a robot's certificate (CN = its id)")
    robot.add_argument("id", help="the robot's id ([robot].id in its config)")
    robot.add_argument("--dir", type=Path, default=Path("certs"), help="the CA's directory")
    robot.add_argument("--operator", action="store_true", help="an operator certificate")

    robots = sub.add_parser("robots", help="per-robot tokens and revocation (state database)")
    rsub = robots.add_subparsers(dest="action", required=True)
    for name, text in (
        ("add", "register a robot (or rotate its token) and print its token"),
        ("revoke", "refuse every credential of a robot issued until now"),
        ("list", "the registered identities"),
    ):
        cmd = rsub.add_parser(name, help=text)
        if name != "list":
            cmd.add_argument("id")
        cmd.add_argument(
            "--state-dir", type=Path, default=Path("state"), help="the server's state directory"
        )
        if name == "add":
            cmd.add_argument("--operator", action="store_true", help="an operator credential")
            cmd.add_argument(
                "--token-file", type=Path, help="write the token here (mode 0600), not stdout"
            )
    return p


def _certs(args: argparse.Namespace) -> None:
    from fedserver.certs import default_hosts, init_ca, issue_robot

    if args.action == "init":
        written = init_ca(args.dir, args.host or default_hosts(), force=args.force)
        for path in written:
            print(path)
        print(
            f"fedserver: serve with --tls-cert {args.dir}/server.pem --tls-key "
            f"{args.dir}/server.key --client-ca {args.dir}/ca.pem; keep {args.dir}/ca.key "
            "offline",
            file=sys.stderr,
        )
        return
    role = "operator" if args.operator else "robot"
    paths = issue_robot(args.dir, args.id, role=role)
    print(paths.cert)
    print(paths.key)
    print(
        f"fedserver: give the robot {paths.cert}, {paths.key} and {args.dir}/ca.pem "
        "([server] tls_cert / tls_key / tls_ca)",
        file=sys.stderr,
    )


def _robots(args: argparse.Namespace) -> None:
    # (only `add` creates a state directory: the README's first step, before the server)
    db = CredentialDB(args.state_dir, create=args.action == "add")
    try:
        if args.action == "add":
            token = db.add(args.id, "operator" if args.operator else "robot")
            if args.token_file is None:
                print(token)
            else:
                fd = os.open(args.token_file, os.O_WRONLY | os.O_CREAT | os.O_TRUNC, 0o600)
                with os.fdopen(fd, "w") as fh:
                    fh.write(token + "\n")
                print(
                    f"fedserver: token of {args.id} written to {args.token_file}", file=sys.stderr
                )
        elif args.action == "revoke":
            if db.revoke(args.id):
                print(
                    f"fedserver: {args.id} revoked (a running server refuses it within a second)",
                    file=sys.stderr,
                )
            else:  # (kept: a certificate issued for it is refused; but a typo shows)
                print(
                    f"fedserver: {args.id} was not registered (no token, never joined); "
                    "recorded as revoked: a certificate issued for it until now is refused",
                    file=sys.stderr,
                )
        else:
            _print_records(db)
    finally:
        db.close()


def _print_records(db: CredentialDB) -> None:
    print(f"{'identity':24s} {'role':9s} {'status':8s} {'token':5s} {'created':20s} last_seen")
    for r in db.records():
        status = "revoked" if r.revoked is not None else "active"
        print(
            f"{r.identity:24s} {r.role:9s} {status:8s} {'yes' if r.has_token else 'no':5s} "
            f"{_stamp(r.created):20s} {_stamp(r.last_seen)}"
        )


def _stamp(when: float | None) -> str:
    if when is None:
        return "-"
    return time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime(when))


def main(argv: list[str]) -> int:
    args = build_parser().parse_args(argv)
    try:
        if args.group == "certs":
            _certs(args)
        else:
            _robots(args)
    except (ValueError, OSError) as exc:
        print(f"fedserver: error: {exc}", file=sys.stderr)
        return 2
    return 0
