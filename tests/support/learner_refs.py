"""Naive references for the learner tests: fixed batches and a float64 numpy forward pass of der's MLPs."""

from __future__ import annotations

import numpy as np
import torch


def fixed_batch(rows: int = 32, seed: int = 0, obs_dim: int = 5, act_dim: int = 2):
    """(batch, importance weights): a replay batch of float32 columns, some rows terminal."""
    rng = np.random.default_rng(seed)
    batch = {
        "obs": rng.standard_normal((rows, obs_dim)),
        "action": rng.uniform(-1, 1, (rows, act_dim)),
        "reward": rng.standard_normal(rows),
        "next_obs": rng.standard_normal((rows, obs_dim)),
        "done": (rng.random(rows) < 0.3).astype(float),
        "discount": 0.99 ** rng.integers(1, 4, rows),
    }
    weights = rng.uniform(0.2, 1.0, rows)
    return {k: v.astype(np.float32) for k, v in batch.items()}, weights.astype(np.float32)


def mlp_numpy(state: dict[str, torch.Tensor], x: np.ndarray, prefix: str = "body") -> np.ndarray:
    """Naive forward pass of shared.nets._mlp from its state dict (Linear, ReLU, ..., Linear)."""
    layers = sorted({int(k.split(".")[-2]) for k in state if k.startswith(prefix + ".")})
    x = x.astype(np.float64)
    for i, layer in enumerate(layers):
        x = (
            x @ state[f"{prefix}.{layer}.weight"].double().numpy().T
            + state[f"{prefix}.{layer}.bias"].double().numpy()
        )
        if i < len(layers) - 1:
            x = np.maximum(x, 0.0)
    return x


def l2_of(state: dict[str, torch.Tensor]) -> float:
    """sum(w**2) / 2 over the weight matrices (not biases) of a state dict."""
    return sum(0.5 * (v.double().numpy() ** 2).sum() for k, v in state.items() if k.endswith("weight"))


def huber(td: np.ndarray, delta: float) -> np.ndarray:
    return np.where(np.abs(td) < delta, 0.5 * td**2, delta * (np.abs(td) - 0.5 * delta))
