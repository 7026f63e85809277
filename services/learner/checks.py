"""The learner role's checks before it starts (`der-learner --check`, `der run`)."""

from __future__ import annotations

from shared.config import RunConfig
from shared.service.preflight import PreflightError
from shared.spec import EnvInfo


def check_learner(cfg: RunConfig, info: EnvInfo) -> list[str]:
    """Training can start: learning_starts transitions fit in replay."""
    if cfg.learner.learning_starts > cfg.replay.capacity_total:
        raise PreflightError(
            "learner.learning_starts",
            f"{cfg.learner.learning_starts:,} transitions can never be in replay "
            f"(replay.capacity_total is {cfg.replay.capacity_total:,}): training would never start",
        )
    return []
