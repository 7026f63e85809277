"""The off-policy learners by name (learner.algorithm): the one place that knows them all."""

from __future__ import annotations

import dataclasses
from typing import Any

from services.learner.algorithms.base import OffPolicyLearner
from services.learner.algorithms.ddpg import DDPG
from services.learner.algorithms.sac import SAC
from services.learner.algorithms.td3 import TD3


def learner_class(algorithm: str) -> type[OffPolicyLearner]:
    """The class `algorithm` names: 'ddpg', 'td3' or 'sac'."""
    classes: dict[str, type[OffPolicyLearner]] = {"ddpg": DDPG, "td3": TD3, "sac": SAC}
    if algorithm not in classes:
        raise ValueError(f"learner.algorithm: expected one of {', '.join(classes)}, got {algorithm!r}")
    return classes[algorithm]


def make_learner(settings: dict[str, Any], obs_dim: int, act_dim: int, seed: int = 0) -> OffPolicyLearner:
    """The learner settings['algorithm'] names, configured from the keys of `settings` (the run config's
    learner section, as a dict) that its config class has; the others are not its business."""
    cls = learner_class(str(settings.get("algorithm", "ddpg")))
    config_cls = cls.config_class()
    names = {f.name for f in dataclasses.fields(config_cls)}
    kwargs = {k: v for k, v in settings.items() if k in names}
    if "hidden" in kwargs:
        kwargs["hidden"] = tuple(kwargs["hidden"])
    return cls(obs_dim, act_dim, config_cls(**kwargs), seed)
