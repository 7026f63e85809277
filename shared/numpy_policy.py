"""The workers' policy: the actor nets of shared/nets.py evaluated in numpy, so no worker imports torch.

A worker runs the actor forward on one observation a step and never trains. In numpy its process
starts without torch (about 4 s of CPU less a worker at every start, and ~200 MiB less memory each:
the paper's 30 workers on one host), and an action costs microseconds, not torch's per-call overhead.

The layout is the one `shared/nets.py` builds, defined here once: `body` is linear layers with ReLU
between them, named `body.{2i}.weight` [out, in] and `body.{2i}.bias` [out]. DDPG's and TD3's Actor
outputs act_dim values and acts with tanh of them; SAC's GaussianActor outputs [mu, log sigma] and
acts with tanh(mu + sigma * eps), log sigma clamped to [LOG_STD_MIN, LOG_STD_MAX]. The weights are the
learner's arrays as published (`nets.actor_state_to_bytes_dict`); tests/unit/shared/test_numpy_policy.py
checks names, shapes and actions against the torch modules.
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np

ALGORITHMS = ("ddpg", "td3", "sac")
LOG_STD_MIN, LOG_STD_MAX = -20.0, 2.0  # SAC's log std clamp (as SB3 and the SAC authors' code)

Layers = list[tuple[np.ndarray, np.ndarray]]  # (weight transposed to [in, out], bias [out]) per layer


def policy_shapes(
    algorithm: str, obs_dim: int, act_dim: int, hidden: Sequence[int]
) -> dict[str, tuple[int, ...]]:
    """The policy's parameter names and shapes, in the order of the net's state dict."""
    if algorithm not in ALGORITHMS:
        raise ValueError(f"learner.algorithm: expected one of {', '.join(ALGORITHMS)}, got {algorithm!r}")
    out = 2 * act_dim if algorithm == "sac" else act_dim
    dims = [int(obs_dim), *(int(h) for h in hidden), int(out)]
    shapes: dict[str, tuple[int, ...]] = {}
    for i in range(len(dims) - 1):
        shapes[f"body.{2 * i}.weight"] = (dims[i + 1], dims[i])
        shapes[f"body.{2 * i}.bias"] = (dims[i + 1],)
    return shapes


class NumpyPolicy:
    """An algorithm's acting policy (DDPG/TD3: deterministic tanh; SAC: squashed Gaussian) in numpy.

    `checked(arrays)` validates published weights without changing the policy (a ValueError says
    what is wrong); `load(layers)` then takes them. Before any load the policy has no weights."""

    def __init__(self, algorithm: str, obs_dim: int, act_dim: int, hidden: Sequence[int]) -> None:
        self.shapes = policy_shapes(algorithm, obs_dim, act_dim, hidden)
        self.algorithm, self.obs_dim, self.act_dim = algorithm, int(obs_dim), int(act_dim)
        self.sampled = algorithm == "sac"
        self.layers: Layers | None = None

    def checked(self, arrays: dict[str, np.ndarray]) -> Layers:
        """The layers `arrays` load as: names, shapes and finiteness checked; float32 copies."""
        missing = sorted(set(self.shapes) - set(arrays))
        unexpected = sorted(set(arrays) - set(self.shapes))
        if missing or unexpected:
            raise ValueError(
                f"actor weights: missing parameters {missing}, unexpected parameters {unexpected}"
            )
        for name, shape in self.shapes.items():
            value = np.asarray(arrays[name])
            if tuple(value.shape) != shape:
                raise ValueError(
                    f"actor weights: parameter {name!r} has shape {tuple(value.shape)}, expected {shape}"
                )
            if not np.all(np.isfinite(value)):
                raise ValueError(f"actor weights: parameter {name!r} contains non-finite values")
        names = list(self.shapes)
        return [
            (
                np.ascontiguousarray(np.asarray(arrays[w], np.float32).T),
                np.array(arrays[b], np.float32),
            )
            for w, b in zip(names[0::2], names[1::2], strict=True)
        ]

    def load(self, layers: Layers) -> None:
        self.layers = layers

    def _body(self, obs: np.ndarray) -> np.ndarray:
        if self.layers is None:
            raise RuntimeError("the policy has no weights yet (load the learner's first)")
        x = np.asarray(obs, np.float32)
        last = len(self.layers) - 1
        for i, (w, b) in enumerate(self.layers):
            x = x @ w + b
            if i < last:
                np.maximum(x, 0.0, out=x)
        return x

    def act(self, obs: np.ndarray) -> np.ndarray:
        """The deterministic action in [-1, 1]: tanh of the output (SAC: of its mean)."""
        return np.tanh(self._body(obs)[..., : self.act_dim])

    def dist(self, obs: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """SAC's (mu, log sigma), each [..., act_dim], log sigma clamped."""
        out = self._body(obs)
        mu, log_std = out[..., : self.act_dim], out[..., self.act_dim :]
        return mu, np.clip(log_std, LOG_STD_MIN, LOG_STD_MAX)
