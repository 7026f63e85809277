"""der-learner: the DDPG learner of a der run."""

from __future__ import annotations

import sys

from shared.service.cli import base_parser, service_main


def main(argv: list[str] | None = None) -> int:
    p = base_parser("der-learner", "Run the learner: DDPG on batches from the shards, publishes weights.")
    p.add_argument(
        "--resume", action="store_true",
        help="continue the run from its newest learner checkpoint (<out_dir>/<run_id>/checkpoints/): nets, "
        "optimisers, targets, normaliser, counters and RNGs; progress.csv is appended to and weights "
        "versions continue above every earlier one. With no checkpoint that loads it refuses to start "
        "(exit 2, saying what it found) unless --fresh is given",
    )  # fmt: skip
    p.add_argument(
        "--fresh", action="store_true",
        help="with --resume: start afresh when no checkpoint loads (config.yaml, progress.csv and "
        "episodes.csv are rewritten; weights versions still continue above every earlier one)",
    )  # fmt: skip

    def build(cfg, args):
        from services.learner.service import LearnerService
        from shared.service.base import StartRefused
        from shared.spec import run_spec

        if args.fresh and not args.resume:
            raise StartRefused("--fresh goes with --resume (without it the learner starts afresh anyway)")
        return LearnerService(cfg, run_spec(cfg), resume=args.resume, fresh=args.fresh)

    def checks(cfg, info, args):
        from services.learner.checks import check_learner

        return check_learner(cfg, info)

    return service_main(p, argv, "learner", build, checks)


if __name__ == "__main__":
    sys.exit(main())
