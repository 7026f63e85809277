"""`der certs init|issue|acl|show` (issue 8); the --certs and --usrpwd flags are in
shared/security/flags.py.

der certs init DIR [--host H ...]        a new CA and one certificate per role, plus a usrpwd file
der certs issue DIR ROLE [--host H ...]  one more certificate from DIR's CA (another actor host, say)
der certs bundle DIR OUT ROLE ...       what each role's host needs (CA cert, its cert and key) in OUT/ROLE
der certs acl CONFIG [--run-id ID]       the access-control rules a run's services enforce, as JSON
der certs show DIR                       each certificate's role, expiry and whether the CA signed it
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

from shared.security.flags import add_security_flags, security_overrides


def _complete(d: Path, hosts: list[str], days: int) -> int:
    """--if-missing with a CA already in `d`: issue only the role certificates (and usrpwd file) it lacks."""
    from shared.security.certs import CERT_ROLES, USRPWD_FILE, CertError, issue, write_usrpwd

    made = []
    try:
        for role in CERT_ROLES:
            if not (d / f"{role}.pem").exists():
                issue(
                    d, role, hosts=hosts, days=days, force=True
                )  # a key without its certificate is replaced
                made.append(role)
        if not (d / USRPWD_FILE).exists():
            write_usrpwd(d)
            made.append(USRPWD_FILE)
    except CertError as e:
        print(f"error: der certs init: {e}", file=sys.stderr)
        return 2
    print(f"{d} already holds a CA; " + (f"made {', '.join(made)}" if made else "nothing to do"))
    return 0


def cmd_init(args: argparse.Namespace) -> int:
    from shared.security.certs import USRPWD_FILE, CertError, init

    if args.if_missing and (Path(args.dir) / "ca.pem").exists():
        return _complete(Path(args.dir), args.host, args.days)
    try:
        issued = init(args.dir, hosts=args.host, days=args.days, force=args.force)
    except CertError as e:
        print(f"error: der certs init: {e}", file=sys.stderr)
        return 2
    users = Path(args.dir) / USRPWD_FILE
    print(f"CA: {issued[0].ca} (its key {Path(args.dir) / 'ca.key'} signs new certificates: keep it off "
          "the machines that only run services)")  # fmt: skip
    for p in issued:
        print(f"  {p.cert.stem:<9} {p.cert}  {p.key}")
    print(f"usrpwd file: {users}")
    print(f"use them: der run CONFIG --certs {args.dir}   (each service CLI takes --certs too)")
    return 0


def cmd_issue(args: argparse.Namespace) -> int:
    from shared.security.certs import CertError, issue

    try:
        p = issue(args.dir, args.role, hosts=args.host, days=args.days, force=args.force, out_name=args.name)
    except CertError as e:
        print(f"error: der certs issue: {e}", file=sys.stderr)
        return 2
    print(f"{args.role}: {p.cert}  {p.key}  (CA {p.ca})")
    return 0


def cmd_bundle(args: argparse.Namespace) -> int:
    from shared.security.certs import CertError, bundle

    if args.name and len(args.role) > 1:
        print("error: der certs bundle: --name names the files of one role: give one ROLE", file=sys.stderr)
        return 2
    try:
        for role in args.role:
            p = bundle(args.dir, role, Path(args.out) / role, name=args.name)
            print(f"{role}: {p.ca}  {p.cert}  {p.key}")
    except CertError as e:
        print(f"error: der certs bundle: {e}", file=sys.stderr)
        return 2
    print(f"no CA key in them: {args.out}/ROLE goes to the hosts (or containers) that run ROLE")
    return 0


def cmd_acl(args: argparse.Namespace) -> int:
    from shared.config import ConfigError, load_config
    from shared.security.session import acl_section

    overrides = [*security_overrides(args), *args.set, *([f"run_id={args.run_id}"] if args.run_id else [])]
    try:
        cfg = load_config(args.config, overrides, generate_run_id=False)
    except ConfigError as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    if not cfg.run_id:
        print("error: der certs acl: the rules name der/<run_id>/ keys: give --run-id", file=sys.stderr)
        return 2
    section = acl_section(cfg.run_id)
    text = json.dumps(section, indent=2)
    if args.out:
        Path(args.out).write_text(text + "\n")
        print(f"wrote {args.out}: use it with --set bus.security.acl_file={args.out}")
    else:
        print(text)
    return 0


def cmd_show(args: argparse.Namespace) -> int:
    from cryptography import x509
    from cryptography.exceptions import InvalidSignature

    from shared.security.certs import CertError, common_name

    d = Path(args.dir)
    ca_path = d / "ca.pem"
    if not ca_path.is_file():
        print(f"error: der certs show: {ca_path} not found", file=sys.stderr)
        return 2
    ca = x509.load_pem_x509_certificate(ca_path.read_bytes())
    for pem in sorted(d.glob("*.pem")):
        if pem == ca_path:
            continue
        try:
            cert = x509.load_pem_x509_certificate(pem.read_bytes())
            role = common_name(pem)
        except (CertError, ValueError) as e:
            print(f"  {pem.name:<16} unreadable: {e}")
            continue
        try:
            cert.verify_directly_issued_by(ca)
            signed = "signed by this CA"
        except (InvalidSignature, ValueError, TypeError):
            signed = "NOT signed by this CA"
        print(f"  {pem.name:<16} role {role:<9} expires {cert.not_valid_after_utc:%Y-%m-%d}  {signed}")
    return 0


def add_certs_commands(sub: argparse._SubParsersAction) -> None:
    from shared.security.certs import CERT_ROLES, DEFAULT_DAYS

    certs = sub.add_parser(
        "certs", help="certificates and access rules for a run on a shared network (docs/security.md)",
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter,
    )  # fmt: skip
    cs = certs.add_subparsers(dest="certs_command", required=True)
    init = cs.add_parser("init", help="make a CA and one certificate per role in DIR, and a usrpwd file")
    init.add_argument("dir", help="folder to write (created)")
    init.add_argument(
        "--host", action="append", default=[], help="a host name or IP the services are reached at"
    )
    init.add_argument("--days", type=int, default=DEFAULT_DAYS, help="validity in days")
    init.add_argument("--force", action="store_true", help="overwrite existing files")
    init.add_argument(
        "--if-missing", action="store_true",
        help="when DIR already holds a CA, keep it and issue only what is missing (compose.yaml: certs)",
    )  # fmt: skip
    init.set_defaults(func=cmd_init)
    iss = cs.add_parser("issue", help="issue one more certificate from DIR's CA")
    iss.add_argument("dir", help="folder holding ca.pem and ca.key")
    iss.add_argument("role", choices=CERT_ROLES, help="the role the certificate proves (its common name)")
    iss.add_argument("--name", help="file name stem (default: the role), e.g. actor-host2")
    iss.add_argument(
        "--host", action="append", default=[], help="a host name or IP the service is reached at"
    )
    iss.add_argument("--days", type=int, default=DEFAULT_DAYS, help="validity in days")
    iss.add_argument("--force", action="store_true", help="overwrite existing files")
    iss.set_defaults(func=cmd_issue)
    bun = cs.add_parser(
        "bundle",
        help="copy each role's files (CA certificate, its certificate and key) into a folder of its own",
        description="Copy into OUT/ROLE only what a service of ROLE needs: ca.pem, ROLE.pem and ROLE.key "
        "(0600), never the CA's key. Give OUT/ROLE to the hosts or containers that run that role "
        "(compose.yaml does, one volume per role; each service then takes --certs OUT/ROLE). It replaces "
        "what OUT/ROLE held.",
    )  # fmt: skip
    bun.add_argument("dir", help="folder holding the CA and the issued certificates (der certs init)")
    bun.add_argument("out", help="folder to write OUT/ROLE in (created)")
    bun.add_argument("role", nargs="+", choices=CERT_ROLES, help="the roles whose files to copy")
    bun.add_argument("--name", help="file name stem in DIR when it is not the role (der certs issue --name)")
    bun.set_defaults(func=cmd_bundle)
    acl = cs.add_parser("acl", help="print (or write) the access-control rules of a run, as JSON")
    acl.add_argument("config", nargs="?", help="run config YAML")
    acl.add_argument("--run-id", help="the run's id (the rules name its keys)")
    acl.add_argument("--set", action="append", default=[], metavar="KEY=VALUE", help="override a config key")
    acl.add_argument("--out", help="write to this file instead of printing")
    add_security_flags(acl)
    acl.set_defaults(func=cmd_acl)
    show = cs.add_parser("show", help="list the certificates in DIR: role, expiry, signed by its CA")
    show.add_argument("dir")
    show.set_defaults(func=cmd_show)
