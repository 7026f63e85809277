"""Actor and critic MLPs for DDPG, and a numpy codec for shipping actor weights to workers."""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np
import torch
from torch import nn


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


def actor_state_to_bytes_dict(actor: nn.Module) -> dict[str, np.ndarray]:
    """Actor parameters as named, contiguous float32 numpy arrays (copies, safe to send)."""
    return {
        name: np.ascontiguousarray(t.detach().cpu().numpy(), dtype=np.float32).copy()
        for name, t in actor.state_dict().items()
    }


def load_actor_arrays(actor: nn.Module, arrays: dict[str, np.ndarray]) -> None:
    """Load arrays made by actor_state_to_bytes_dict, checking names, shapes and finiteness first."""
    # Validate everything before touching the module, so a bad message never leaves it half-loaded.
    actor.load_state_dict(actor_tensors(actor, arrays))


def actor_tensors(actor: nn.Module, arrays: dict[str, np.ndarray]) -> dict[str, torch.Tensor]:
    """The state dict `arrays` (made by actor_state_to_bytes_dict) load into `actor` as: names, shapes and
    finiteness checked (a ValueError says what is wrong); `actor` itself is not changed."""
    own = actor.state_dict()
    missing = sorted(set(own) - set(arrays))
    unexpected = sorted(set(arrays) - set(own))
    if missing or unexpected:
        raise ValueError(f"actor weights: missing parameters {missing}, unexpected parameters {unexpected}")
    loaded: dict[str, torch.Tensor] = {}
    for name, target in own.items():
        value = np.asarray(arrays[name])
        if tuple(value.shape) != tuple(target.shape):
            raise ValueError(
                f"actor weights: parameter {name!r} has shape {tuple(value.shape)}, "
                f"expected {tuple(target.shape)}"
            )
        if not np.all(np.isfinite(value)):
            raise ValueError(f"actor weights: parameter {name!r} contains non-finite values")
        loaded[name] = torch.as_tensor(value.astype(np.float32, copy=True), dtype=target.dtype)
    return loaded
