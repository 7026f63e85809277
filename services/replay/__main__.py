"""der-replay: one prioritized replay shard with a demonstration zone."""

from __future__ import annotations

import sys

from shared.service import base_parser, cli_config_or_exit, serve_until_signal, setup_logging


def main(argv: list[str] | None = None) -> int:
    p = base_parser("der-replay", "Run one replay shard of a der run (prioritized replay + DER demo zone).")
    p.add_argument("--shard-id", type=int, required=True, help="this shard's index, 0..replay.num_shards-1")
    args = p.parse_args(argv)
    setup_logging(args.log_level)
    cfg = cli_config_or_exit(args)
    from services.replay.service import ReplayService
    from shared.spec import run_spec

    return serve_until_signal(ReplayService(cfg, run_spec(cfg), args.shard_id), args.check)


if __name__ == "__main__":
    sys.exit(main())
