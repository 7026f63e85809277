"""What DDPG, TD3 and SAC share: the config fields, batch checks, one optimiser step, target updates,
checkpoints. Pure torch, no transport; each algorithm (ddpg.py, td3.py, sac.py) adds only its losses.

`make_learner` (registry.py) builds the one `learner.algorithm` names. Every algorithm takes the same batches
(the replay's six columns, n-step discounts included, plus importance weights) and returns |TD| per row as
the new priorities, so replay, n-step, PER, DER and transport do not depend on which one trains.
"""

from __future__ import annotations

import abc
import copy
import dataclasses
from dataclasses import dataclass
from typing import Any, Literal

import numpy as np
import torch
from torch import nn
from torch.nn import functional as F

from shared.nets import Actor, actor_state_to_bytes_dict
from shared.protocol.transitions import COLUMNS


@dataclass
class OffPolicyConfig:
    """Hyper-parameters every algorithm has; defaults follow the paper's appendix and RLlib Ape-X DDPG."""

    hidden: tuple[int, ...] = (64, 64)
    """Hidden layer sizes of actor and critic (peg-in-hole 64x64, lap joint 256x256)."""
    actor_lr: float = 1e-3
    """Adam learning rate of the actor."""
    critic_lr: float = 1e-3
    """Adam learning rate of the critic(s)."""
    actor_loss_coeff: float = 0.1
    """Multiplier on the actor loss."""
    critic_loss_coeff: float = 1.0
    """Multiplier on the weighted critic loss."""
    critic_loss: Literal["huber", "mse"] = "huber"
    """Per-row critic loss on the TD error: Huber (RLlib Ape-X) or squared error (SB3, the TD3/SAC papers)."""
    huber_delta: float = 1.0
    """Huber loss threshold on the TD error."""
    target_update_samples: int = 50_000
    """Hard target copy (tau = 1) each time this many more samples have been trained on (target_tau None)."""
    target_tau: float | None = 0.005
    """Polyak averaging target <- (1 - tau) target + tau online at each target step (as SB3, TD3, SAC);
    None: hard copies every target_update_samples (the paper's Ape-X)."""
    l2_reg: float = 1e-6
    """L2 coefficient: l2_reg * sum(w**2) / 2 over non-bias weights, as RLlib's tf.nn.l2_loss."""
    grad_clip: float | None = None
    """Clip each network's gradient to this global L2 norm; None leaves gradients alone."""

    def __post_init__(self) -> None:
        self.hidden = tuple(int(h) for h in self.hidden)
        if not self.hidden or any(h < 1 for h in self.hidden):
            raise ValueError(f"hidden: expected one or more sizes >= 1, got {self.hidden}")
        for name in ("actor_lr", "critic_lr", "huber_delta"):
            _positive(self, name)
        for name in ("actor_loss_coeff", "critic_loss_coeff", "l2_reg"):
            value = getattr(self, name)
            if not (np.isfinite(value) and value >= 0):
                raise ValueError(f"{name}: expected a finite value >= 0, got {value}")
        if self.critic_loss not in ("huber", "mse"):
            raise ValueError(f"critic_loss: expected 'huber' or 'mse', got {self.critic_loss!r}")
        if int(self.target_update_samples) != self.target_update_samples or self.target_update_samples < 1:
            raise ValueError(
                f"target_update_samples: expected an integer >= 1, got {self.target_update_samples}"
            )
        if self.target_tau is not None and not (np.isfinite(self.target_tau) and 0 < self.target_tau <= 1):
            raise ValueError(f"target_tau: expected None or a value in (0, 1], got {self.target_tau}")
        if self.grad_clip is not None and not (np.isfinite(self.grad_clip) and self.grad_clip > 0):
            raise ValueError(f"grad_clip: expected None or a finite value > 0, got {self.grad_clip}")


def _positive(cfg: Any, name: str) -> None:
    value = getattr(cfg, name)
    if not (np.isfinite(value) and value > 0):
        raise ValueError(f"{name}: expected a finite value > 0, got {value}")


def weights_only(net: nn.Module) -> list[nn.Parameter]:
    """The weight matrices of a network; biases are not L2-regularised (as in RLlib)."""
    return [p for name, p in net.named_parameters() if not name.endswith("bias")]


def l2_value(weights: list[nn.Parameter]) -> torch.Tensor:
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


def as_tensors(batch: dict[str, np.ndarray], weights: np.ndarray) -> dict[str, torch.Tensor]:
    """Zero-copy tensors of a batch already checked (float32, right shapes, finite)."""
    out = {k: torch.from_numpy(batch[k]) for k in COLUMNS}
    out["weights"] = torch.from_numpy(weights)
    return out


_ZERO = torch.zeros(())  # the penalty when it is not read (never written to)


class Net:
    """One trained network: its parameters (cached: walking the module every step costs about 10% of an
    update), the weight matrices L2 applies to, and its Adam optimiser."""

    def __init__(self, module: nn.Module, lr: float) -> None:
        self.module = module
        self.params = list(module.parameters())
        self.l2_weights = weights_only(module)
        self.opt = torch.optim.Adam(self.params, lr=lr, fused=True)


class OffPolicyLearner(abc.ABC):
    """The common part of an off-policy actor-critic learner; subclasses build their networks in
    `_build()` and implement `_update(t, metrics)`."""

    algorithm = ""

    def __init__(self, obs_dim: int, act_dim: int, cfg: OffPolicyConfig | None = None, seed: int = 0) -> None:
        self.obs_dim, self.act_dim = int(obs_dim), int(act_dim)
        self.cfg = cfg if cfg is not None else self.config_class()()
        if not isinstance(self.cfg, self.config_class()):
            raise TypeError(f"{type(self).__name__} takes a {self.config_class().__name__}")
        # Seed only the initial weights, leaving the caller's global torch RNG untouched; the noise of
        # the targets and of sampled actions comes from the learner's own generator (checkpointed).
        with torch.random.fork_rng(devices=[]):
            torch.manual_seed(seed)
            self._build()
        self.generator = torch.Generator().manual_seed(int(seed) + 1)
        self.samples_trained = 0
        self._rows_before = 0  # samples_trained before the update in progress (for target_step)
        self.target_updates = 0
        self.updates = 0
        self._targets: list[tuple[nn.Module, nn.Module]] = self._target_pairs()
        self._target_params = [
            (list(target.parameters()), list(online.parameters())) for online, target in self._targets
        ]

    # ---- what a subclass provides ------------------------------------------------------------------
    @classmethod
    def config_class(cls) -> type[OffPolicyConfig]:
        return OffPolicyConfig

    @abc.abstractmethod
    def _build(self) -> None:
        """Create the networks, their targets and optimisers (under the seeded RNG)."""

    @abc.abstractmethod
    def _target_pairs(self) -> list[tuple[nn.Module, nn.Module]]:
        """(online, target) module pairs that target updates copy or average."""

    @abc.abstractmethod
    def _update(self, t: dict[str, torch.Tensor], metrics: bool) -> tuple[torch.Tensor, dict[str, Any]]:
        """The algorithm's losses and optimiser steps on one batch: (|TD| per row, metric tensors)."""

    # ---- batches -----------------------------------------------------------------------------------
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

    # ---- pieces the algorithms share ---------------------------------------------------------------
    def critic_rows(self, q: torch.Tensor, y: torch.Tensor) -> torch.Tensor:
        """The per-row critic loss on q - y (Huber or squared error)."""
        if self.cfg.critic_loss == "mse":
            return F.mse_loss(q, y, reduction="none")
        return F.huber_loss(q, y, reduction="none", delta=self.cfg.huber_delta)

    def step(self, net: Net, loss: torch.Tensor, metrics: bool) -> torch.Tensor:
        """One Adam step of `net` on `loss` (+ its L2 penalty); returns the penalty's value before the
        step (0 when not read)."""
        l2 = self.cfg.l2_reg
        penalty = l2_value(net.l2_weights) if metrics and l2 > 0 else _ZERO
        for p in net.params:  # opt.zero_grad(set_to_none=True) without its profiler hooks and loops (~12 us)
            p.grad = None
        # inputs= keeps e.g. the actor loss from writing (and paying for) gradients of the critic's weights.
        loss.backward(inputs=net.params)
        if l2 > 0:
            # The gradient of l2 * sum(w**2) / 2 is l2 * w, added straight to each weight's gradient
            # (before clipping, as when it was a term of the loss): the same maths, to float32 rounding,
            # without the penalty's autograd graph (a pow, sum and add per matrix, and their backward).
            with torch.no_grad():
                for w in net.l2_weights:
                    if w.grad is None:  # no data gradient reached it: the penalty's alone
                        w.grad = l2 * w
                    else:
                        w.grad.add_(w, alpha=l2)
        if self.cfg.grad_clip is not None:
            nn.utils.clip_grad_norm_(net.params, self.cfg.grad_clip)
        net.opt.step()
        return penalty

    def target_step(self, rows_before: int) -> None:
        """Called where the algorithm updates its targets: Polyak with target_tau, else a hard copy when
        the trained samples passed a multiple of target_update_samples since `rows_before`."""
        cfg = self.cfg
        if cfg.target_tau is not None:
            with torch.no_grad():
                for target, online in self._target_params:
                    torch._foreach_lerp_(target, online, cfg.target_tau)
            self.target_updates += 1
        elif self.samples_trained // cfg.target_update_samples > rows_before // cfg.target_update_samples:
            self.update_targets()

    def update_targets(self) -> None:
        """Hard copy (tau = 1) of the online networks into the targets."""
        for online, target in self._targets:
            target.load_state_dict(online.state_dict())
        self.target_updates += 1

    # ---- one learner step --------------------------------------------------------------------------
    def update(
        self,
        batch: dict[str, np.ndarray],
        weights: np.ndarray,
        *,
        checked: bool = False,
        metrics: bool = True,
    ) -> tuple[dict[str, float], np.ndarray]:
        """One learner step on a normalised batch; returns metrics and |TD| priorities.

        `checked`: the caller guarantees float32 columns of the right shapes, finite, with finite weights
        >= 0 (the learner's feeder validated them), so they go to torch without another pass. `metrics`:
        False returns {} and skips reading the losses (the learner reads them every few updates)."""
        t = as_tensors(batch, weights) if checked else self._check_batch(batch, weights)
        self._rows_before = self.samples_trained
        self.samples_trained += int(t["reward"].shape[0])
        self.updates += 1
        td, values = self._update(t, metrics)
        td_abs = td.detach().abs().numpy()  # a fresh float32 tensor's memory: no copy needed
        if not metrics:
            return {}, td_abs
        names = list(values)
        with torch.no_grad():  # every scalar metric in one read, not one .item() each
            read = torch.stack([torch.as_tensor(values[k], dtype=torch.float32) for k in names]).tolist()
        out = dict(zip(names, read, strict=True))
        l2 = self.cfg.l2_reg
        result = {
            "critic_loss": out.pop("critic_data") + l2 * out.pop("critic_l2"),
            "actor_loss": out.pop("actor_data") + l2 * out.pop("actor_l2"),
            "mean_q": out.pop("mean_q"),
            "td_abs_mean": float(td_abs.mean()),
            "samples_trained": float(self.samples_trained),
            "target_updates": float(self.target_updates),
        }
        result.update(out)
        return result, td_abs

    # ---- acting and shipping -----------------------------------------------------------------------
    def act(self, obs_normalised: np.ndarray) -> np.ndarray:
        """Deterministic action(s) in [-1, 1] for one [obs_dim] or a batch [n, obs_dim] of observations."""
        obs = np.asarray(obs_normalised, dtype=np.float32)
        if obs.shape[-1:] != (self.obs_dim,) or obs.ndim > 2:
            raise ValueError(f"obs: expected shape [{self.obs_dim}] or [n, {self.obs_dim}], got {obs.shape}")
        with torch.no_grad():
            return self.actor(torch.from_numpy(obs)).numpy()

    def actor_weights(self) -> dict[str, np.ndarray]:
        """Policy parameters as named float32 arrays, for publishing to workers."""
        return actor_state_to_bytes_dict(self.actor)

    # ---- checkpoints -------------------------------------------------------------------------------
    @abc.abstractmethod
    def _stateful(self) -> dict[str, Any]:
        """name -> module, optimiser or tensor saved in checkpoints."""

    def state_dict(self) -> dict[str, Any]:
        """Everything needed to resume training (a deep copy: later updates do not change it)."""
        state: dict[str, Any] = {
            "algorithm": self.algorithm,
            "obs_dim": self.obs_dim,
            "act_dim": self.act_dim,
            "config": dataclasses.asdict(self.cfg),
            "samples_trained": self.samples_trained,
            "target_updates": self.target_updates,
            "updates": self.updates,
            "generator": self.generator.get_state(),
        }
        for name, obj in self._stateful().items():
            state[name] = obj.state_dict() if hasattr(obj, "state_dict") else obj.detach().clone()
        return copy.deepcopy(state)

    def load_state_dict(self, state: dict[str, Any]) -> None:
        """Restore from state_dict(); algorithm, dimensions and hidden sizes must match this instance."""
        algorithm = state.get("algorithm", "ddpg")  # checkpoints before TD3 and SAC were all DDPG
        if algorithm != self.algorithm:
            raise ValueError(f"checkpoint: algorithm is {algorithm!r}, expected {self.algorithm!r}")
        dims = (state.get("obs_dim"), state.get("act_dim"))
        if dims != (self.obs_dim, self.act_dim):
            raise ValueError(
                f"checkpoint: (obs_dim, act_dim) is {dims}, expected {(self.obs_dim, self.act_dim)}"
            )
        hidden = tuple(state.get("config", {}).get("hidden", ()))
        if hidden != self.cfg.hidden:
            raise ValueError(f"checkpoint: hidden is {hidden}, expected {self.cfg.hidden}")
        for name, obj in self._stateful().items():
            if hasattr(obj, "load_state_dict"):
                obj.load_state_dict(state[name])
            else:
                with torch.no_grad():
                    obj.copy_(state[name])
        if "generator" in state:
            self.generator.set_state(state["generator"])
        self.samples_trained = int(state["samples_trained"])
        self.target_updates = int(state["target_updates"])
        self.updates = int(state["updates"])


class DeterministicLearner(OffPolicyLearner):
    """What DDPG and TD3 share: a tanh actor, a critic of `critic_class` (one Q or twin Qs), their targets and
    Adam optimisers, and the checkpointed state of those six."""

    critic_class: type[nn.Module]

    def _build(self) -> None:
        h = self.cfg.hidden
        self.actor = Actor(self.obs_dim, self.act_dim, h)
        self.critic = self.critic_class(self.obs_dim, self.act_dim, h)
        self.actor_target = frozen_copy(self.actor)
        self.critic_target = frozen_copy(self.critic)
        self.actor_net = Net(self.actor, self.cfg.actor_lr)
        self.critic_net = Net(self.critic, self.cfg.critic_lr)

    def _target_pairs(self) -> list[tuple[nn.Module, nn.Module]]:
        return [(self.actor, self.actor_target), (self.critic, self.critic_target)]

    def _stateful(self) -> dict[str, Any]:
        return {
            "actor": self.actor, "critic": self.critic, "actor_target": self.actor_target,
            "critic_target": self.critic_target, "actor_opt": self.actor_net.opt,
            "critic_opt": self.critic_net.opt,
        }  # fmt: skip


def frozen_copy(module: nn.Module) -> nn.Module:
    """A target network: a deep copy that autograd leaves alone."""
    return copy.deepcopy(module).requires_grad_(False)
