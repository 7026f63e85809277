"""der-pool: the success pool of a der run."""

from __future__ import annotations

import sys

from shared.service import base_parser, cli_config_or_exit, serve_until_signal, setup_logging


def main(argv: list[str] | None = None) -> int:
    p = base_parser(
        "der-pool", "Run the success pool: whole successful episodes, served at random to shards."
    )
    args = p.parse_args(argv)
    setup_logging(args.log_level)
    cfg = cli_config_or_exit(args)
    from services.pool.service import PoolService
    from shared.spec import run_spec

    return serve_until_signal(PoolService(cfg, run_spec(cfg)), args.check)


if __name__ == "__main__":
    sys.exit(main())
