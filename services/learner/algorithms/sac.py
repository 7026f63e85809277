"""SAC (Haarnoja et al. 2018, with the learned temperature of the second paper) learner maths; pure
torch, no transport.

A tanh-squashed Gaussian policy, twin critics with a target pair (no target actor), and a soft target
y = r + discount * (1 - done) * (min Q'(s', a') - alpha * log pi(a'|s')), a' ~ pi(s'). The temperature
alpha is learned towards `target_entropy` (default -act_dim) unless `learn_alpha` is off. Shared parts
are in base.py; |TD| for the priorities is the larger of the two critics'.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any

import numpy as np
import torch

from services.learner.algorithms.base import Net, OffPolicyConfig, OffPolicyLearner, frozen_copy
from shared.nets import GaussianActor, TwinCritic


@dataclass
class SACConfig(OffPolicyConfig):
    """SAC's own settings on top of the shared ones (defaults: SB3's SAC)."""

    init_alpha: float = 1.0
    """Entropy temperature at the start (the fixed value when learn_alpha is off)."""
    learn_alpha: bool = True
    """Learn alpha so that the policy's entropy tracks target_entropy."""
    alpha_lr: float | None = None
    """Adam learning rate of log alpha (None: actor_lr)."""
    target_entropy: float | None = None
    """Entropy alpha is tuned towards (None: -act_dim)."""

    def __post_init__(self) -> None:
        super().__post_init__()
        if not (np.isfinite(self.init_alpha) and self.init_alpha > 0):
            raise ValueError(f"init_alpha: expected a finite value > 0, got {self.init_alpha}")
        if self.alpha_lr is not None and not (np.isfinite(self.alpha_lr) and self.alpha_lr > 0):
            raise ValueError(f"alpha_lr: expected None or a finite value > 0, got {self.alpha_lr}")
        if self.target_entropy is not None and not np.isfinite(self.target_entropy):
            raise ValueError(f"target_entropy: expected None or a finite value, got {self.target_entropy}")


class SAC(OffPolicyLearner):
    """Gaussian actor, twin critics and their target, the temperature; update() is one critic step, one
    actor step, one temperature step, then a target update."""

    algorithm = "sac"

    @classmethod
    def config_class(cls) -> type[OffPolicyConfig]:
        return SACConfig

    def _build(self) -> None:
        cfg = self.cfg
        self.actor = GaussianActor(self.obs_dim, self.act_dim, cfg.hidden)
        self.critic = TwinCritic(self.obs_dim, self.act_dim, cfg.hidden)
        self.critic_target = frozen_copy(self.critic)
        self.actor_net = Net(self.actor, cfg.actor_lr)
        self.critic_net = Net(self.critic, cfg.critic_lr)
        self.log_alpha = torch.tensor(math.log(cfg.init_alpha), requires_grad=cfg.learn_alpha)
        self.alpha_opt = torch.optim.Adam(
            [self.log_alpha], lr=cfg.alpha_lr if cfg.alpha_lr is not None else cfg.actor_lr
        )
        self.target_entropy = float(cfg.target_entropy if cfg.target_entropy is not None else -self.act_dim)

    def _target_pairs(self) -> list[tuple[torch.nn.Module, torch.nn.Module]]:
        return [(self.critic, self.critic_target)]

    def _stateful(self) -> dict[str, Any]:
        return {
            "actor": self.actor, "critic": self.critic, "critic_target": self.critic_target,
            "actor_opt": self.actor_net.opt, "critic_opt": self.critic_net.opt, "alpha_opt": self.alpha_opt,
            "log_alpha": self.log_alpha,
        }  # fmt: skip

    @property
    def alpha(self) -> float:
        return float(self.log_alpha.detach().exp())

    def td_targets(
        self, reward: torch.Tensor, next_obs: torch.Tensor, done: torch.Tensor, discount: torch.Tensor,
        alpha: torch.Tensor,
    ) -> torch.Tensor:  # fmt: skip
        """y = r + discount * (1 - done) * (min(Q1', Q2')(s', a') - alpha * log pi(a'|s')), a' ~ pi(s')."""
        with torch.no_grad():
            a_next, logp_next = self.actor.sample(next_obs, self.generator)
            q1, q2 = self.critic_target(next_obs, a_next)
            return reward + discount * (1.0 - done) * (torch.minimum(q1, q2) - alpha * logp_next)

    def _update(self, t: dict[str, torch.Tensor], metrics: bool) -> tuple[torch.Tensor, dict[str, Any]]:
        cfg = self.cfg
        alpha = self.log_alpha.detach().exp()  # this step's temperature, for every loss below
        y = self.td_targets(t["reward"], t["next_obs"], t["done"], t["discount"], alpha)
        q1, q2 = self.critic(t["obs"], t["action"])
        critic_data = (t["weights"] * (self.critic_rows(q1, y) + self.critic_rows(q2, y))).mean()
        if cfg.critic_loss_coeff != 1.0:
            critic_data = cfg.critic_loss_coeff * critic_data
        critic_l2 = self.step(self.critic_net, critic_data, metrics)
        # The actor against the just-updated critics.
        a_pi, logp = self.actor.sample(t["obs"], self.generator)
        q1_pi, q2_pi = self.critic(t["obs"], a_pi)
        actor_data = cfg.actor_loss_coeff * (alpha * logp - torch.minimum(q1_pi, q2_pi)).mean()
        actor_l2 = self.step(self.actor_net, actor_data, metrics)
        if cfg.learn_alpha:
            alpha_loss = -(self.log_alpha * (logp.detach() + self.target_entropy)).mean()
            self.log_alpha.grad = None
            alpha_loss.backward()
            self.alpha_opt.step()
        self.target_step(self._rows_before)
        td = torch.maximum((q1 - y).abs(), (q2 - y).abs())
        values = {"critic_data": critic_data, "critic_l2": critic_l2, "actor_data": actor_data,
                  "actor_l2": actor_l2, "mean_q": q1.mean(), "alpha": alpha,
                  "entropy": -logp.detach().mean()} if metrics else {}  # fmt: skip
        return td, values
