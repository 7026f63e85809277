"""der-actor: env workers that feed the shards and the success pool."""

from __future__ import annotations

import sys

from shared.service import base_parser, cli_config_or_exit, serve_until_signal, setup_logging


def main(argv: list[str] | None = None) -> int:
    p = base_parser("der-actor", "Run an actor: N env worker processes sending experience to the shards.")
    p.add_argument("--workers", type=int, help="number of worker processes (overrides actor.workers)")
    p.add_argument("--actor-id", default="0", help="this actor's name, unique within the run")
    args = p.parse_args(argv)
    if args.workers is not None:
        args.set.append(f"actor.workers={args.workers}")
    setup_logging(args.log_level)
    cfg = cli_config_or_exit(args)
    from services.actor.service import ActorService
    from shared.spec import run_spec

    return serve_until_signal(
        ActorService(cfg, run_spec(cfg), args.actor_id, log_level=args.log_level), args.check
    )


if __name__ == "__main__":
    sys.exit(main())
