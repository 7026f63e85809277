"""der-actor: env workers that feed the shards and the success pool."""

from __future__ import annotations

import sys

from shared.service.cli import base_parser, service_main


def main(argv: list[str] | None = None) -> int:
    p = base_parser("der-actor", "Run an actor: N env worker processes sending experience to the shards.")
    p.add_argument("--workers", type=int, help="number of worker processes (overrides actor.workers)")
    p.add_argument("--actor-id", default="0", help="this actor's name, unique within the run")

    def build(cfg, args):
        from services.actor.service import ActorService
        from shared.spec import run_spec

        return ActorService(cfg, run_spec(cfg), args.actor_id, log_level=args.log_level)

    def workers(args) -> list[str]:
        return [] if args.workers is None else [f"actor.workers={args.workers}"]

    return service_main(p, argv, "actor", build, overrides=workers)


if __name__ == "__main__":
    sys.exit(main())
