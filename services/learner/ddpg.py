"""DDPG learner maths (Ape-X DDPG as in the paper's appendix); pure torch, no transport."""

from __future__ import annotations

import copy
import dataclasses
from dataclasses import dataclass
from typing import Any

import numpy as np
import torch
from torch import nn
from torch.nn import functional as F

from shared.nets import Actor, Critic, actor_state_to_bytes_dict
from shared.transitions import COLUMNS


@dataclass
class DDPGConfig:
    """DDPG hyper-parameters; defaults follow the paper's appendix and RLlib Ape-X DDPG."""

    hidden: tuple[int, ...] = (64, 64)
    """Hidden layer sizes of actor and critic (peg-in-hole 64x64, lap joint 256x256)."""
    actor_lr: float = 1e-3
    """Adam learning rate of the actor."""
    critic_lr: float = 1e-3
    """Adam learning rate of the critic."""
    actor_loss_coeff: float = 0.1
    """Multiplier on the actor loss -mean(Q(s, pi(s)))."""
    critic_loss_coeff: float = 1.0
    """Multiplier on the weighted Huber critic loss."""
    huber_delta: float = 1.0
    """Huber loss threshold on the TD error."""
    target_update_samples: int = 50_000
    """Hard target copy (tau = 1) each time this many more samples have been trained on."""
    l2_reg: float = 1e-6
    """L2 coefficient: l2_reg * sum(w**2) / 2 over non-bias weights, as RLlib's tf.nn.l2_loss."""
    grad_clip: float | None = None
    """Clip each network's gradient to this global L2 norm; None leaves gradients alone."""

    def __post_init__(self) -> None:
        self.hidden = tuple(int(h) for h in self.hidden)
        if not self.hidden or any(h < 1 for h in self.hidden):
            raise ValueError(f"hidden: expected one or more sizes >= 1, got {self.hidden}")
        for name in ("actor_lr", "critic_lr", "huber_delta"):
            value = getattr(self, name)
            if not (np.isfinite(value) and value > 0):
                raise ValueError(f"{name}: expected a finite value > 0, got {value}")
        for name in ("actor_loss_coeff", "critic_loss_coeff", "l2_reg"):
            value = getattr(self, name)
            if not (np.isfinite(value) and value >= 0):
                raise ValueError(f"{name}: expected a finite value >= 0, got {value}")
        if int(self.target_update_samples) != self.target_update_samples or self.target_update_samples < 1:
            raise ValueError(
                f"target_update_samples: expected an integer >= 1, got {self.target_update_samples}"
            )
        if self.grad_clip is not None and not (np.isfinite(self.grad_clip) and self.grad_clip > 0):
            raise ValueError(f"grad_clip: expected None or a finite value > 0, got {self.grad_clip}")


def _weights_only(net: nn.Module) -> list[nn.Parameter]:
    """The weight matrices of a network; biases are not L2-regularised (as in RLlib)."""
    return [p for name, p in net.named_parameters() if not name.endswith("bias")]


def _l2_value(weights: list[nn.Parameter]) -> torch.Tensor:
    """sum(w**2) / 2, i.e. tf.nn.l2_loss summed over the given tensors: a 0-d tensor outside autograd
    (taken before the optimiser step changes the weights in place; read with the other metrics)."""
    with torch.no_grad():
        flat = torch.cat([w.view(-1) for w in weights])  # 3 ops whatever the depth
        return 0.5 * torch.vdot(flat, flat)


def _raise_non_finite(arrays: dict[str, np.ndarray]) -> None:
    """Names the first column holding a NaN or inf, if any."""
    for key, arr in arrays.items():
        if not np.isfinite(arr).all():
            raise ValueError(f"batch: column {key!r} contains non-finite values")


def _as_tensors(batch: dict[str, np.ndarray], weights: np.ndarray) -> dict[str, torch.Tensor]:
    out = {k: torch.from_numpy(batch[k]) for k in COLUMNS}
    out["weights"] = torch.from_numpy(weights)
    return out


class DDPG:
    """Actor, critic, their hard-updated targets and Adam optimisers; update() is one learner step."""

    def __init__(self, obs_dim: int, act_dim: int, cfg: DDPGConfig | None = None, seed: int = 0) -> None:
        self.obs_dim, self.act_dim = int(obs_dim), int(act_dim)
        self.cfg = cfg if cfg is not None else DDPGConfig()
        # Seed only the initial weights, leaving the caller's global torch RNG untouched.
        with torch.random.fork_rng(devices=[]):
            torch.manual_seed(seed)
            self.actor = Actor(self.obs_dim, self.act_dim, self.cfg.hidden)
            self.critic = Critic(self.obs_dim, self.act_dim, self.cfg.hidden)
        self.actor_target = copy.deepcopy(self.actor).requires_grad_(False)
        self.critic_target = copy.deepcopy(self.critic).requires_grad_(False)
        # Parameter lists are cached: walking the modules every step costs about 10% of an update.
        self._actor_params, self._critic_params = (
            list(self.actor.parameters()),
            list(self.critic.parameters()),
        )
        self._actor_l2, self._critic_l2 = _weights_only(self.actor), _weights_only(self.critic)
        self.actor_opt = torch.optim.Adam(self._actor_params, lr=self.cfg.actor_lr, fused=True)
        self.critic_opt = torch.optim.Adam(self._critic_params, lr=self.cfg.critic_lr, fused=True)
        self.samples_trained = 0
        self.target_updates = 0
        self.updates = 0

    def _check_batch(self, batch: dict[str, np.ndarray], weights: np.ndarray) -> dict[str, torch.Tensor]:
        missing = [k for k in COLUMNS if k not in batch]
        if missing:
            raise ValueError(f"batch: missing columns {missing}")
        rows = int(np.shape(batch["reward"])[0]) if np.ndim(batch["reward"]) else 0
        if rows < 1:
            raise ValueError(
                f"batch: expected at least one row, got reward shape {np.shape(batch['reward'])}"
            )
        shapes = {
            "obs": (rows, self.obs_dim),
            "next_obs": (rows, self.obs_dim),
            "action": (rows, self.act_dim),
        }
        arrays: dict[str, np.ndarray] = {}
        for key in COLUMNS:
            arr = np.asarray(batch[key], dtype=np.float32)
            want = shapes.get(key, (rows,))
            if arr.shape != want:
                _raise_non_finite(arrays)  # an earlier column's NaN is named first, as column by column
                raise ValueError(f"batch: column {key!r} has shape {arr.shape}, expected {want}")
            arrays[key] = arr
        w = np.asarray(weights, dtype=np.float32)
        if w.shape != (rows,):
            _raise_non_finite(arrays)
            raise ValueError(f"weights: shape {w.shape}, expected {(rows,)}")
        # One finiteness pass over the six columns and the weights (a copy of ~37 KB for 256 rows costs
        # less than seven isfinite + all pairs); what failed is worked out only when something did.
        if not np.isfinite(np.concatenate([*(a.reshape(-1) for a in arrays.values()), w])).all():
            _raise_non_finite(arrays)
            raise ValueError("weights: importance weights must be finite and >= 0")
        if (w < 0).any():
            raise ValueError("weights: importance weights must be finite and >= 0")
        out = {k: torch.from_numpy(a) for k, a in arrays.items()}
        out["weights"] = torch.from_numpy(w)
        return out

    def _step(
        self,
        opt: torch.optim.Optimizer,
        params: list[nn.Parameter],
        loss: torch.Tensor,
        l2_weights: list[nn.Parameter],
    ) -> None:
        for p in params:  # opt.zero_grad(set_to_none=True) without its profiler hooks and loops (~12 us)
            p.grad = None
        # inputs= keeps the actor loss from writing (and paying for) gradients of the critic's weights.
        loss.backward(inputs=params)
        l2 = self.cfg.l2_reg
        if l2 > 0:
            # The gradient of l2 * sum(w**2) / 2 is l2 * w, added straight to each weight's gradient
            # (before clipping, as when it was a term of the loss): the same maths, to float32 rounding,
            # without the penalty's autograd graph (a pow, sum and add per matrix, and their backward).
            with torch.no_grad():
                for w in l2_weights:
                    if w.grad is None:  # no data gradient reached it: the penalty's alone
                        w.grad = l2 * w
                    else:
                        w.grad.add_(w, alpha=l2)
        if self.cfg.grad_clip is not None:
            nn.utils.clip_grad_norm_(params, self.cfg.grad_clip)
        opt.step()

    def td_targets(
        self, reward: torch.Tensor, next_obs: torch.Tensor, done: torch.Tensor, discount: torch.Tensor
    ) -> torch.Tensor:
        """y = r + discount * (1 - done) * Q'(s', pi'(s')); discount already holds gamma**m."""
        with torch.no_grad():
            q_next = self.critic_target(next_obs, self.actor_target(next_obs))
            return reward + discount * (1.0 - done) * q_next

    def update(
        self,
        batch: dict[str, np.ndarray],
        weights: np.ndarray,
        *,
        checked: bool = False,
        metrics: bool = True,
    ) -> tuple[dict[str, float], np.ndarray]:
        """One critic and one actor Adam step on a normalised batch; returns metrics and |TD| priorities.

        `checked`: the caller guarantees float32 columns of the right shapes, finite, with finite weights
        >= 0 (the learner's feeder validated them), so they go to torch without another pass. `metrics`:
        False returns {} and skips reading the losses (the learner reads them every few updates)."""
        t = _as_tensors(batch, weights) if checked else self._check_batch(batch, weights)
        cfg = self.cfg
        y = self.td_targets(t["reward"], t["next_obs"], t["done"], t["discount"])
        q = self.critic(t["obs"], t["action"])
        td = q - y
        huber = F.huber_loss(q, y, reduction="none", delta=cfg.huber_delta)
        # Each loss is its data term (differentiated) plus l2_reg * sum(w**2) / 2 over the net's weight
        # matrices, whose gradient _step adds directly; the penalty's value is taken before the step.
        critic_data_loss = (t["weights"] * huber).mean()
        if cfg.critic_loss_coeff != 1.0:
            critic_data_loss = cfg.critic_loss_coeff * critic_data_loss
        zero = torch.zeros(())
        critic_l2 = _l2_value(self._critic_l2) if metrics and cfg.l2_reg > 0 else zero
        self._step(self.critic_opt, self._critic_params, critic_data_loss, self._critic_l2)

        # The actor is trained against the just-updated critic (one step each, critic first).
        q_pi = self.critic(t["obs"], self.actor(t["obs"]))
        actor_data_loss = -cfg.actor_loss_coeff * q_pi.mean()
        actor_l2 = _l2_value(self._actor_l2) if metrics and cfg.l2_reg > 0 else zero
        self._step(self.actor_opt, self._actor_params, actor_data_loss, self._actor_l2)

        rows = int(td.shape[0])
        before = self.samples_trained // cfg.target_update_samples
        self.samples_trained += rows
        self.updates += 1
        if self.samples_trained // cfg.target_update_samples > before:
            self.update_targets()
        td_abs = td.detach().abs().numpy()  # a fresh float32 tensor's memory: no copy needed
        if not metrics:
            return {}, td_abs
        with torch.no_grad():  # every scalar metric in one read, not one .item() each
            c_data, c_l2, a_data, a_l2, mean_q = torch.stack(
                [critic_data_loss, critic_l2, actor_data_loss, actor_l2, q.mean()]
            ).tolist()
        metrics = {
            "critic_loss": c_data + cfg.l2_reg * c_l2,
            "actor_loss": a_data + cfg.l2_reg * a_l2,
            "mean_q": mean_q,
            "td_abs_mean": float(td_abs.mean()),
            "samples_trained": float(self.samples_trained),
            "target_updates": float(self.target_updates),
        }
        return metrics, td_abs

    def update_targets(self) -> None:
        """Hard copy (tau = 1) of the online networks into the targets."""
        self.actor_target.load_state_dict(self.actor.state_dict())
        self.critic_target.load_state_dict(self.critic.state_dict())
        self.target_updates += 1

    def act(self, obs_normalised: np.ndarray) -> np.ndarray:
        """Deterministic action(s) in [-1, 1] for one [obs_dim] or a batch [n, obs_dim] of observations."""
        obs = np.asarray(obs_normalised, dtype=np.float32)
        if obs.shape[-1:] != (self.obs_dim,) or obs.ndim > 2:
            raise ValueError(f"obs: expected shape [{self.obs_dim}] or [n, {self.obs_dim}], got {obs.shape}")
        with torch.no_grad():
            return self.actor(torch.from_numpy(obs)).numpy()

    def actor_weights(self) -> dict[str, np.ndarray]:
        """Actor parameters as named float32 arrays, for publishing to workers."""
        return actor_state_to_bytes_dict(self.actor)

    def state_dict(self) -> dict[str, Any]:
        """Everything needed to resume training (a deep copy: later updates do not change it)."""
        state = {
            "obs_dim": self.obs_dim,
            "act_dim": self.act_dim,
            "config": dataclasses.asdict(self.cfg),
            "actor": self.actor.state_dict(),
            "critic": self.critic.state_dict(),
            "actor_target": self.actor_target.state_dict(),
            "critic_target": self.critic_target.state_dict(),
            "actor_opt": self.actor_opt.state_dict(),
            "critic_opt": self.critic_opt.state_dict(),
            "samples_trained": self.samples_trained,
            "target_updates": self.target_updates,
            "updates": self.updates,
        }
        return copy.deepcopy(state)

    def load_state_dict(self, state: dict[str, Any]) -> None:
        """Restore from state_dict(); dimensions and hidden sizes must match this instance."""
        dims = (state.get("obs_dim"), state.get("act_dim"))
        if dims != (self.obs_dim, self.act_dim):
            raise ValueError(
                f"checkpoint: (obs_dim, act_dim) is {dims}, expected {(self.obs_dim, self.act_dim)}"
            )
        hidden = tuple(state.get("config", {}).get("hidden", ()))
        if hidden != self.cfg.hidden:
            raise ValueError(f"checkpoint: hidden is {hidden}, expected {self.cfg.hidden}")
        self.actor.load_state_dict(state["actor"])
        self.critic.load_state_dict(state["critic"])
        self.actor_target.load_state_dict(state["actor_target"])
        self.critic_target.load_state_dict(state["critic_target"])
        self.actor_opt.load_state_dict(state["actor_opt"])
        self.critic_opt.load_state_dict(state["critic_opt"])
        self.samples_trained = int(state["samples_trained"])
        self.target_updates = int(state["target_updates"])
        self.updates = int(state["updates"])
