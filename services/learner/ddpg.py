"""DDPG learner maths (Ape-X DDPG as in the paper's appendix); pure torch, no transport.

The shared parts (batch checks, optimiser steps, target updates, checkpoints) are in offpolicy.py."""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import torch

from services.learner.offpolicy import Net, OffPolicyConfig, OffPolicyLearner, frozen_copy
from shared.nets import Actor, Critic


@dataclass
class DDPGConfig(OffPolicyConfig):
    """DDPG hyper-parameters: only the shared ones (offpolicy.py)."""


class DDPG(OffPolicyLearner):
    """Actor, critic, their targets and Adam optimisers; update() is one critic step then one actor step."""

    algorithm = "ddpg"

    @classmethod
    def config_class(cls) -> type[OffPolicyConfig]:
        return DDPGConfig

    def _build(self) -> None:
        h = self.cfg.hidden
        self.actor = Actor(self.obs_dim, self.act_dim, h)
        self.critic = Critic(self.obs_dim, self.act_dim, h)
        self.actor_target = frozen_copy(self.actor)
        self.critic_target = frozen_copy(self.critic)
        self.actor_net = Net(self.actor, self.cfg.actor_lr)
        self.critic_net = Net(self.critic, self.cfg.critic_lr)

    def _target_pairs(self) -> list[tuple[torch.nn.Module, torch.nn.Module]]:
        return [(self.actor, self.actor_target), (self.critic, self.critic_target)]

    def _stateful(self) -> dict[str, Any]:
        return {
            "actor": self.actor, "critic": self.critic, "actor_target": self.actor_target,
            "critic_target": self.critic_target, "actor_opt": self.actor_net.opt,
            "critic_opt": self.critic_net.opt,
        }  # fmt: skip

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
