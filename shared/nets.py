"""Actor and critic MLPs for DDPG, TD3 and SAC, and a numpy codec for shipping actor weights to workers.

DDPG and TD3 act with a deterministic tanh policy (`Actor`); SAC with a tanh-squashed Gaussian
(`GaussianActor`), whose deterministic action is tanh of its mean. `make_policy` builds the one an
algorithm's workers run, so learner, workers and `der render` agree on the weights' names and shapes;
the workers evaluate it in numpy (shared/numpy_policy.py, which defines the layout).
"""

from __future__ import annotations

import math
from collections.abc import Sequence

import numpy as np
import torch
from torch import nn
from torch.nn import functional as F

from shared.numpy_policy import ALGORITHMS, LOG_STD_MAX, LOG_STD_MIN


def _mlp(in_dim: int, hidden: Sequence[int], out_dim: int) -> nn.Sequential:
    """Linear layers with ReLU between them and no activation on the output."""
    layers: list[nn.Module] = []
    width = in_dim
    for size in hidden:
        layers += [nn.Linear(width, int(size)), nn.ReLU()]
        width = int(size)
    layers.append(nn.Linear(width, out_dim))
    return nn.Sequential(*layers)


def _check_dims(obs_dim: int, act_dim: int, hidden: Sequence[int]) -> None:
    if obs_dim < 1 or act_dim < 1:
        raise ValueError(f"obs_dim and act_dim must be >= 1, got obs_dim={obs_dim}, act_dim={act_dim}")
    if any(int(h) < 1 for h in hidden):
        raise ValueError(f"hidden sizes must be >= 1, got {tuple(hidden)}")


class Actor(nn.Module):
    """Deterministic policy pi(s) in [-1, 1]^act_dim (tanh output)."""

    def __init__(self, obs_dim: int, act_dim: int, hidden: Sequence[int] = (64, 64)) -> None:
        super().__init__()
        _check_dims(obs_dim, act_dim, hidden)
        self.obs_dim, self.act_dim, self.hidden = obs_dim, act_dim, tuple(int(h) for h in hidden)
        self.body = _mlp(obs_dim, self.hidden, act_dim)

    def forward(self, obs: torch.Tensor) -> torch.Tensor:
        return torch.tanh(self.body(obs))


class GaussianActor(nn.Module):
    """SAC's policy: u ~ N(mu(s), sigma(s)^2), a = tanh(u) in [-1, 1]^act_dim.

    One MLP outputs [mu, log sigma] (2 x act_dim); log sigma is clamped to [LOG_STD_MIN, LOG_STD_MAX].
    forward() is the deterministic action tanh(mu) (evaluation, `der render`); sample() draws actions
    with their log-probabilities, tanh's change of variables included."""

    def __init__(self, obs_dim: int, act_dim: int, hidden: Sequence[int] = (64, 64)) -> None:
        super().__init__()
        _check_dims(obs_dim, act_dim, hidden)
        self.obs_dim, self.act_dim, self.hidden = obs_dim, act_dim, tuple(int(h) for h in hidden)
        self.body = _mlp(obs_dim, self.hidden, 2 * act_dim)

    def dist(self, obs: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """(mu, log sigma), each [..., act_dim]."""
        out = self.body(obs)
        mu, log_std = out[..., : self.act_dim], out[..., self.act_dim :]
        return mu, log_std.clamp(LOG_STD_MIN, LOG_STD_MAX)

    def forward(self, obs: torch.Tensor) -> torch.Tensor:
        return torch.tanh(self.dist(obs)[0])

    def sample(
        self, obs: torch.Tensor, generator: torch.Generator | None = None
    ) -> tuple[torch.Tensor, torch.Tensor]:
        """(a, log pi(a|s)): a = tanh(mu + sigma * eps), eps ~ N(0, I) (reparameterised, differentiable)."""
        mu, log_std = self.dist(obs)
        eps = torch.randn(mu.shape, generator=generator, dtype=mu.dtype)
        return squashed_sample(mu, log_std, eps)


def squashed_sample(
    mu: torch.Tensor, log_std: torch.Tensor, eps: torch.Tensor
) -> tuple[torch.Tensor, torch.Tensor]:
    """a = tanh(u), u = mu + exp(log_std) * eps, and log pi(a) = log N(u; mu, sigma) - sum log(1 - a^2).

    log(1 - tanh(u)^2) is written as 2 (log 2 - u - softplus(-2u)), which stays finite where a is +-1."""
    u = mu + log_std.exp() * eps
    log_normal = (-0.5 * eps.pow(2) - log_std - 0.5 * math.log(2.0 * math.pi)).sum(-1)
    log_det = (2.0 * (math.log(2.0) - u - F.softplus(-2.0 * u))).sum(-1)
    return torch.tanh(u), log_normal - log_det


def make_policy(algorithm: str, obs_dim: int, act_dim: int, hidden: Sequence[int]) -> nn.Module:
    """The policy network an algorithm's workers act with (and whose weights the learner publishes)."""
    if algorithm == "sac":
        return GaussianActor(obs_dim, act_dim, hidden)
    if algorithm in ("ddpg", "td3"):
        return Actor(obs_dim, act_dim, hidden)
    raise ValueError(f"learner.algorithm: expected one of {', '.join(ALGORITHMS)}, got {algorithm!r}")


class Critic(nn.Module):
    """Action value Q(s, a); state and action are concatenated at the input."""

    def __init__(self, obs_dim: int, act_dim: int, hidden: Sequence[int] = (64, 64)) -> None:
        super().__init__()
        _check_dims(obs_dim, act_dim, hidden)
        self.obs_dim, self.act_dim, self.hidden = obs_dim, act_dim, tuple(int(h) for h in hidden)
        self.body = _mlp(obs_dim + act_dim, self.hidden, 1)

    def forward(self, obs: torch.Tensor, action: torch.Tensor) -> torch.Tensor:
        """Q values with shape [batch]."""
        return self.body(torch.cat([obs, action], dim=-1)).squeeze(-1)


class TwinCritic(nn.Module):
    """Two independent critics Q1, Q2 (TD3, SAC: the target takes their minimum)."""

    def __init__(self, obs_dim: int, act_dim: int, hidden: Sequence[int] = (64, 64)) -> None:
        super().__init__()
        self.q1 = Critic(obs_dim, act_dim, hidden)
        self.q2 = Critic(obs_dim, act_dim, hidden)
        self.obs_dim, self.act_dim, self.hidden = self.q1.obs_dim, self.q1.act_dim, self.q1.hidden

    def forward(self, obs: torch.Tensor, action: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """(Q1, Q2), each [batch]."""
        x = torch.cat([obs, action], dim=-1)
        return self.q1.body(x).squeeze(-1), self.q2.body(x).squeeze(-1)


def actor_state_to_bytes_dict(actor: nn.Module) -> dict[str, np.ndarray]:
    """Actor parameters as named, contiguous float32 numpy arrays (copies, safe to send)."""
    return {
        name: np.ascontiguousarray(t.detach().cpu().numpy(), dtype=np.float32).copy()
        for name, t in actor.state_dict().items()
    }
