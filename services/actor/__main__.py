"""der-actor: env workers that feed the shards and the success pool."""

from __future__ import annotations

import argparse
import os
import socket
import sys

from shared.service.cli import add_until_done_flag, base_parser, service_main

AUTO_ID = "auto"


def actor_id(value: str) -> str:
    """--actor-id: a name, or `auto` for this host's name (a container's: distinct under compose's --scale,
    and the same after the container restarts, so a restarted actor keeps its seeds)."""
    from shared.protocol.keys import MAX_INSTANCE_LEN, check_token

    name = socket.gethostname() if value == AUTO_ID else value
    longest = MAX_INSTANCE_LEN - len(".w999")  # its workers are <actor id>.w<i> in liveliness keys
    try:
        check_token(name, "actor id")
    except ValueError as e:
        raise argparse.ArgumentTypeError(str(e)) from None
    if len(name) > longest:
        raise argparse.ArgumentTypeError(
            f"actor id {name[:80]!r} is {len(name)} characters; at most {longest}"
        )
    return name


def main(argv: list[str] | None = None) -> int:
    p = base_parser("der-actor", "Run an actor: N env worker processes sending experience to the shards.")
    p.add_argument("--workers", type=int, help="number of worker processes (overrides actor.workers)")
    p.add_argument(
        "--actor-id", type=actor_id, default=os.environ.get("DER_ACTOR_ID", "0"),
        help="this actor's name, unique within the run; its workers' seeds follow from it. `auto`: this "
        "host's name (one actor per container or host). Default: $DER_ACTOR_ID, else 0",
    )  # fmt: skip
    add_until_done_flag(p)

    def build(cfg, args):
        from services.actor.service import ActorService
        from shared.spec import run_spec

        return ActorService(cfg, run_spec(cfg), args.actor_id, log_level=args.log_level)

    def workers(args) -> list[str]:
        return [] if args.workers is None else [f"actor.workers={args.workers}"]

    return service_main(p, argv, "actor", build, overrides=workers)


if __name__ == "__main__":
    sys.exit(main())
