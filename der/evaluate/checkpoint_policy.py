"""The greedy policy of a learner checkpoint (runs/ID/checkpoints/*.pt), for `der render` and `der eval`:
the actor network with the run's observation normaliser, deterministic (SAC: the mean action)."""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np


@dataclass
class CheckpointPolicy:
    path: str
    algorithm: str
    obs_dim: int
    act_dim: int
    config: dict[str, Any]  # the run's resolved config, as the checkpoint holds it (may be empty)
    _actor: Any
    _norm: Any

    def __call__(self, obs: np.ndarray) -> np.ndarray:
        """obs (the env's) -> action in the policy's units [-1, 1]."""
        import torch

        with torch.no_grad():
            return self._actor(torch.from_numpy(self._norm.normalize(obs)[None]))[0].numpy()

    def check_spaces(self, env: Any) -> None:
        """ValueError when the env's observation/action shapes are not the ones the policy trained on."""
        if env.observation_space.shape != (self.obs_dim,) or env.action_space.shape != (self.act_dim,):
            raise ValueError(
                f"{self.path} was trained with obs/act dims {self.obs_dim}/{self.act_dim}, the env has "
                f"{env.observation_space.shape}/{env.action_space.shape}"
            )


def load_checkpoint_policy(path: str) -> CheckpointPolicy:
    """The checkpoint's policy; ValueError naming the file when it is not a der learner checkpoint."""
    import torch

    from shared.nets import make_policy
    from shared.normalize import RunningMeanStd

    try:
        # Tensors and plain data only: a checkpoint is a file from anywhere, and unpickling one with
        # weights_only=False runs whatever code it names (issue 36).
        state = torch.load(path, map_location="cpu", weights_only=True)
        learner, norm_state = state.get("learner", state.get("ddpg")), state["normalizer"]
        obs_dim, act_dim = int(learner["obs_dim"]), int(learner["act_dim"])
    except Exception as e:  # torch.load raises pickle, zip, OS and runtime errors alike
        raise ValueError(f"{path}: not a der learner checkpoint ({type(e).__name__}: {e})") from None
    algorithm = str(learner.get("algorithm", "ddpg"))
    try:
        actor = make_policy(algorithm, obs_dim, act_dim, tuple(learner["config"]["hidden"]))
        actor.load_state_dict(learner["actor"])
        norm = RunningMeanStd.from_dict(norm_state)
    except (KeyError, ValueError, RuntimeError, TypeError) as e:
        raise ValueError(f"{path}: its policy does not load ({e})") from None
    actor.eval()
    config = state.get("config") if isinstance(state.get("config"), dict) else {}
    return CheckpointPolicy(str(path), algorithm, obs_dim, act_dim, config, actor, norm)
