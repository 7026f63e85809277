"""`der run`'s checks before it starts a process: the ones every service runs (shared/service/preflight.py),
then each role's own (services/<role>/checks.py), for the roles this host runs. `der run --check` runs
them and exits. A failed check raises PreflightError, which names the config key.
"""

from __future__ import annotations

from services.learner.checks import check_learner
from services.replay.checks import check_replay
from shared.config import RunConfig
from shared.service.preflight import check_env, check_security, describe_env

ROLES = ("pool", "replay", "learner", "actor")


def check_run(
    cfg: RunConfig, roles: tuple[str, ...] = ROLES, shard_ids: list[int] | None = None
) -> list[str]:
    """Every check that applies to these roles; returns one line per finding, raises PreflightError."""
    info = check_env(cfg.env)
    lines = [describe_env(cfg, info)]
    if "replay" in roles:
        ids = list(range(cfg.replay.num_shards)) if shard_ids is None else shard_ids
        lines += check_replay(cfg, info, ids)
    if "learner" in roles:
        lines += check_learner(cfg, info)
    return lines + check_security(cfg, roles)
