"""What of the workers' observation statistics reaches the learner's normaliser (pure: numpy only).

Every summary is checked the same way (a bad one raises ValueError naming the field); whether it is then
folded in depends on `learner.obs_norm` and `learner.obs_norm_freeze_steps`:

- obs_norm off: never. The normaliser stays the identity up to the clip.
- obs_norm on, no freeze: always (a running mean/std over every observation the workers saw).
- obs_norm on, freeze at N: until N agent env steps are counted, then the statistics are held. Once a
  policy is good its states narrow (a balanced pole sits near 0), the running std shrinks and the nets'
  inputs keep being rescaled under them; a freeze keeps the scaling learnt early (which force/torque
  inputs need) and stops that drift (docs/experiments.md).
"""

from __future__ import annotations

from typing import Any

from shared.normalize import RunningMeanStd, checked_moments


class ObsStats:
    def __init__(self, dim: int, clip: float, enabled: bool, freeze_steps: int | None) -> None:
        if freeze_steps is not None and freeze_steps < 1:
            raise ValueError(f"freeze_steps: expected None or >= 1, got {freeze_steps}")
        self.norm = RunningMeanStd(dim, clip=clip)
        self.enabled, self.freeze_steps = bool(enabled), freeze_steps
        self.dirty = True  # the feeder has not had these statistics yet
        self.frozen_at: int | None = None  # the env-step count at which the statistics were first held

    def learning(self, env_steps: int) -> bool:
        """Whether a summary arriving at `env_steps` agent env steps is folded in."""
        return self.enabled and (self.freeze_steps is None or env_steps < self.freeze_steps)

    def take(self, env_steps: int, count: Any, mean: Any, m2: Any) -> bool:
        """Check a worker's (count, mean, m2) and fold it in while the statistics learn; True if folded."""
        if not self.learning(env_steps):
            checked_moments(self.norm.dim, count, mean, m2)  # checked all the same, then dropped
            if self.enabled and self.frozen_at is None:
                self.frozen_at = int(env_steps)
            return False
        self.norm.merge(count, mean, m2)
        self.dirty = True
        return True

    def load(self, state: dict[str, Any]) -> None:
        """The normaliser of a checkpoint (a resumed run past its freeze stays frozen: `learning` is a
        function of the env-step count, which the checkpoint also restores)."""
        self.norm = RunningMeanStd.from_dict(state)
        self.dirty = True

    def stats(self) -> dict[str, Any]:
        return {"obs_norm_count": int(self.norm.count), "obs_norm_frozen_at": self.frozen_at}
