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
        "versions continue above every earlier one (a fresh start when there is no checkpoint)",
    )  # fmt: skip

    def build(cfg, args):
        from services.learner.service import LearnerService
        from shared.spec import run_spec

        return LearnerService(cfg, run_spec(cfg), resume=args.resume)

    def checks(cfg, info, args):
        from services.learner.checks import check_learner

        return check_learner(cfg, info)

    return service_main(p, argv, "learner", build, checks)


if __name__ == "__main__":
    sys.exit(main())
