"""--certs and --usrpwd: the security flags every service's command line and `der run` share, as
shorthands for the bus.security keys (issue 8).
"""

from __future__ import annotations

import argparse


def add_security_flags(p: argparse.ArgumentParser) -> None:
    """--certs / --usrpwd: shorthands for the bus.security keys."""
    p.add_argument(
        "--certs", metavar="DIR",
        help="turn on mutual TLS with the certificates in DIR (der certs init): sets bus.security.tls=true "
        "and bus.security.certs_dir=DIR; the service uses DIR/<its role>.pem",
    )  # fmt: skip
    p.add_argument(
        "--usrpwd", metavar="FILE",
        help="Zenoh user/password authentication from FILE ('role:password' lines): sets "
        "bus.security.usrpwd_file",
    )  # fmt: skip


def security_overrides(args: argparse.Namespace) -> list[str]:
    out = []
    if getattr(args, "certs", None):
        out += ["bus.security.tls=true", f"bus.security.certs_dir={args.certs}"]
    if getattr(args, "usrpwd", None):
        out.append(f"bus.security.usrpwd_file={args.usrpwd}")
    return out
