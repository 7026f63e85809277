"""TD3 (Fujimoto et al. 2018) learner maths; pure torch, no transport.

Twin critics with the target taking their minimum, target policy smoothing (clipped Gaussian noise on
the target action) and a delayed actor: the actor and the targets move every `policy_delay` critic
steps. Shared parts are in base.py; |TD| for the priorities is the larger of the two critics'.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np
import torch

from services.learner.algorithms.base import DeterministicLearner, OffPolicyConfig
from shared.nets import TwinCritic


@dataclass
class TD3Config(OffPolicyConfig):
    """TD3's own settings on top of the shared ones (defaults: the TD3 paper and SB3)."""

    policy_delay: int = 2
    """Critic steps per actor (and target) step."""
    target_noise: float = 0.2
    """Std of the Gaussian noise on the target action, in [-1, 1] policy units."""
    target_noise_clip: float = 0.5
    """That noise is clipped to +-this."""

    def __post_init__(self) -> None:
        super().__post_init__()
        if int(self.policy_delay) != self.policy_delay or self.policy_delay < 1:
            raise ValueError(f"policy_delay: expected an integer >= 1, got {self.policy_delay}")
        for name in ("target_noise", "target_noise_clip"):
            value = getattr(self, name)
            if not (np.isfinite(value) and value >= 0):
                raise ValueError(f"{name}: expected a finite value >= 0, got {value}")


class TD3(DeterministicLearner):
    """Deterministic actor, twin critics, their targets; update() is one critic step and, every
    policy_delay updates, one actor step and a target update."""

    algorithm = "td3"
    critic_class = TwinCritic

    @classmethod
    def config_class(cls) -> type[OffPolicyConfig]:
        return TD3Config

    def _build(self) -> None:
        super()._build()
        self._actor_loss = torch.zeros(())  # the last actor step's, for metrics between actor steps
        self._actor_l2 = torch.zeros(())
        self._last_target_rows = 0  # trained samples at the last target step (hard copies count from there)

    def target_actions(self, next_obs: torch.Tensor) -> torch.Tensor:
        """pi'(s') + clip(N(0, target_noise^2), +-target_noise_clip), clipped to [-1, 1]."""
        cfg = self.cfg
        a = self.actor_target(next_obs)
        if cfg.target_noise > 0:
            noise = torch.randn(a.shape, generator=self.generator) * cfg.target_noise
            a = a + noise.clamp(-cfg.target_noise_clip, cfg.target_noise_clip)
        return a.clamp(-1.0, 1.0)

    def td_targets(
        self, reward: torch.Tensor, next_obs: torch.Tensor, done: torch.Tensor, discount: torch.Tensor
    ) -> torch.Tensor:
        """y = r + discount * (1 - done) * min(Q1', Q2')(s', a'), a' the smoothed target action."""
        with torch.no_grad():
            q1, q2 = self.critic_target(next_obs, self.target_actions(next_obs))
            return reward + discount * (1.0 - done) * torch.minimum(q1, q2)

    def _update(self, t: dict[str, torch.Tensor], metrics: bool) -> tuple[torch.Tensor, dict[str, Any]]:
        cfg = self.cfg
        y = self.td_targets(t["reward"], t["next_obs"], t["done"], t["discount"])
        q1, q2 = self.critic(t["obs"], t["action"])
        critic_data = (t["weights"] * (self.critic_rows(q1, y) + self.critic_rows(q2, y))).mean()
        if cfg.critic_loss_coeff != 1.0:
            critic_data = cfg.critic_loss_coeff * critic_data
        critic_l2 = self.step(self.critic_net, critic_data, metrics)
        if self.updates % cfg.policy_delay == 0:
            q_pi, _ = self.critic(t["obs"], self.actor(t["obs"]))  # Q1 only, as in the paper
            self._actor_loss = -cfg.actor_loss_coeff * q_pi.mean()
            self._actor_l2 = self.step(self.actor_net, self._actor_loss, metrics)
            self.target_step(self._last_target_rows)
            self._last_target_rows = self.samples_trained
        td = torch.maximum((q1 - y).abs(), (q2 - y).abs())
        values = {"critic_data": critic_data, "critic_l2": critic_l2, "actor_data": self._actor_loss.detach(),
                  "actor_l2": self._actor_l2, "mean_q": q1.mean()} if metrics else {}  # fmt: skip
        return td, values

    def load_state_dict(self, state: dict[str, Any]) -> None:
        super().load_state_dict(state)
        self._last_target_rows = self.samples_trained
