"""der-learner: the DDPG learner of a der run."""

from __future__ import annotations

import sys

from shared.service import base_parser, service_main


def main(argv: list[str] | None = None) -> int:
    p = base_parser("der-learner", "Run the learner: DDPG on batches from the shards, publishes weights.")

    def build(cfg, args):
        from services.learner.service import LearnerService
        from shared.spec import run_spec

        return LearnerService(cfg, run_spec(cfg))

    return service_main(p, argv, "learner", build)


if __name__ == "__main__":
    sys.exit(main())
