"""der-pool: the success pool of a der run."""

from __future__ import annotations

import sys

from shared.service.cli import add_restore_flag, add_until_done_flag, base_parser, service_main


def main(argv: list[str] | None = None) -> int:
    p = base_parser(
        "der-pool", "Run the success pool: whole successful episodes, served at random to shards."
    )

    add_restore_flag(p)
    add_until_done_flag(p)

    def build(cfg, args):
        from services.pool.service import PoolService
        from shared.spec import run_spec

        return PoolService(cfg, run_spec(cfg), restore=args.restore)

    return service_main(p, argv, "pool", build)


if __name__ == "__main__":
    sys.exit(main())
