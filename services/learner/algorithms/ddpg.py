"""DDPG learner maths (Ape-X DDPG as in the paper's appendix); pure torch, no transport.

The shared parts (batch checks, optimiser steps, target updates, checkpoints, and the nets DDPG and TD3
both build) are in base.py."""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import torch

from services.learner.algorithms.base import DeterministicLearner, OffPolicyConfig
from shared.nets import Critic


@dataclass
class DDPGConfig(OffPolicyConfig):
    """DDPG hyper-parameters: only the shared ones (base.py)."""


class DDPG(DeterministicLearner):
    """Actor, critic, their targets and Adam optimisers; update() is one critic step then one actor step."""

    algorithm = "ddpg"
    critic_class = Critic

    @classmethod
    def config_class(cls) -> type[OffPolicyConfig]:
        return DDPGConfig

    def td_targets(
        self, reward: torch.Tensor, next_obs: torch.Tensor, done: torch.Tensor, discount: torch.Tensor
    ) -> torch.Tensor:
        """y = r + discount * (1 - done) * Q'(s', pi'(s')); discount already holds gamma**m."""
        with torch.no_grad():
            q_next = self.critic_target(next_obs, self.actor_target(next_obs))
            return reward + discount * (1.0 - done) * q_next

    def _update(self, t: dict[str, torch.Tensor], metrics: bool) -> tuple[torch.Tensor, dict[str, Any]]:
        cfg = self.cfg
        y = self.td_targets(t["reward"], t["next_obs"], t["done"], t["discount"])
        q = self.critic(t["obs"], t["action"])
        critic_data = (t["weights"] * self.critic_rows(q, y)).mean()
        if cfg.critic_loss_coeff != 1.0:
            critic_data = cfg.critic_loss_coeff * critic_data
        critic_l2 = self.step(self.critic_net, critic_data, metrics)
        # The actor is trained against the just-updated critic (one step each, critic first).
        actor_data = -cfg.actor_loss_coeff * self.critic(t["obs"], self.actor(t["obs"])).mean()
        actor_l2 = self.step(self.actor_net, actor_data, metrics)
        self.target_step(self._rows_before)
        values = {"critic_data": critic_data, "critic_l2": critic_l2, "actor_data": actor_data,
                  "actor_l2": actor_l2, "mean_q": q.mean()} if metrics else {}  # fmt: skip
        return q - y, values
