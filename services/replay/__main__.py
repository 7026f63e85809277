"""der-replay: one prioritized replay shard with a demonstration zone."""

from __future__ import annotations

import sys

from shared.service.cli import add_restore_flag, add_until_done_flag, base_parser, service_main


def main(argv: list[str] | None = None) -> int:
    p = base_parser("der-replay", "Run one replay shard of a der run (prioritized replay + DER demo zone).")
    p.add_argument("--shard-id", type=int, required=True, help="this shard's index, 0..replay.num_shards-1")
    add_restore_flag(p)
    add_until_done_flag(p)

    def build(cfg, args):
        from services.replay.service import ReplayService
        from shared.spec import run_spec

        return ReplayService(cfg, run_spec(cfg), args.shard_id, restore=args.restore)

    def checks(cfg, info, args):
        from services.replay.checks import check_replay

        return check_replay(cfg, info, [args.shard_id])

    return service_main(p, argv, "replay", build, checks)


if __name__ == "__main__":
    sys.exit(main())
