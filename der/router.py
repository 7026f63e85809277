"""`der router`: a Zenoh router for runs spread over hosts.

    der router --listen tcp/0.0.0.0:7447 [--connect tcp/OTHER-ROUTER:7447] [--set bus.lease_ms=2000]

Without a router, der's services are peers: each listens, connects to a well-known one, and gossip links
every pair directly (a full mesh, N(N-1)/2 links). With one, each service is a client of it
(`--set bus.mode=client --set bus.hub=null --connect tcp/ROUTER:7447`) and holds one link, and the
router forwards between them; routers connected to each other forward between their clients. Several
runs may share a router: every key lives under der/<run_id>/, so runs never see each other's messages.

The router is a Zenoh session in router mode from eclipse-zenoh's own library (the pip package has no
`zenohd` binary), with the services' lease, message size limit and size filter (shared/bus/session.py).
It runs until SIGTERM or Ctrl-C, and prints one line when it listens. Mutual TLS through a router is not
offered yet: der's access rules are matched on the certificate of the peer a message comes from, which
behind a router is the router's, so a router would have to enforce them for its clients; `--certs` is
refused with that reason, and a run that needs TLS uses the peer mesh (docs/security.md).
"""

from __future__ import annotations

import argparse
import json
import signal
import sys
import threading
from typing import Any

NO_SECURITY = (
    "error: der router: TLS and user/password (bus.security) are not offered yet through a router: der's "
    "access rules are matched on the certificate of the peer a message comes from, which behind a router is "
    "the router's. Run the services as a peer mesh for a secured run (docs/security.md)"
)


def add_router_command(sub: argparse._SubParsersAction) -> None:
    r = sub.add_parser(
        "router", help="a Zenoh router that der's services join as clients (for many hosts)",
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter,
    )  # fmt: skip
    r.add_argument(
        "--listen", action="append", default=[], metavar="ENDPOINT",
        help="endpoint to accept services and routers on (default tcp/0.0.0.0:7447)",
    )  # fmt: skip
    r.add_argument(
        "--connect", action="append", default=[], metavar="ENDPOINT", help="another router to connect to"
    )
    r.add_argument("config", nargs="?", help="run config YAML whose bus section to use (lease, size limits)")
    r.add_argument("--set", action="append", default=[], metavar="KEY=VALUE", help="override a config key")
    r.add_argument("--certs", metavar="DIR", help="refused: TLS through a router is not offered yet")
    r.add_argument("--usrpwd", metavar="FILE", help="refused: not offered through a router yet")
    r.set_defaults(func=cmd_router)


def cmd_router(args: argparse.Namespace) -> int:
    from shared.config import ConfigError, load_config

    if args.certs or args.usrpwd:
        print(NO_SECURITY, file=sys.stderr)
        return 2
    try:
        cfg = load_config(args.config, args.set)
    except ConfigError as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    if cfg.bus.security.tls or cfg.bus.security.usrpwd_file:
        print(NO_SECURITY, file=sys.stderr)
        return 2
    listen = args.listen or ["tcp/0.0.0.0:7447"]
    import zenoh

    from shared.bus.session import zenoh_config

    conf = zenoh_config(cfg.bus, [], list(args.connect))
    conf.insert_json5("mode", json.dumps("router"))
    conf.insert_json5("listen/endpoints", json.dumps(listen))
    zenoh.init_log_from_env_or("error")
    try:
        session = zenoh.open(conf)
    except zenoh.ZError as e:
        print(f"error: der router: cannot listen on {', '.join(listen)}: {e}", file=sys.stderr)
        return 1
    stop = threading.Event()

    def _on_signal(_signum: int, _frame: Any) -> None:
        stop.set()

    signal.signal(signal.SIGTERM, _on_signal)
    signal.signal(signal.SIGINT, _on_signal)
    print(f"der router {session.info.zid()} listening on {', '.join(listen)}", flush=True)
    stop.wait()
    session.close()
    print("der router stopped", flush=True)
    return 0
