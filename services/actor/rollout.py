"""Worker-side pure pieces: Ape-X noise schedule, budget shares, OU noise and fixed-size fragments (the
n-step returns are in shared/nstep.py, which shards and the learner use too)."""

from __future__ import annotations

import numpy as np

from shared.protocol.transitions import PackedColumns, RowChunks, num_rows, pack_columns


def per_worker_noise_scale(base_scale: float, worker_index: int, num_workers: int) -> float:
    """Ape-X exploration schedule: base_scale * 0.4 ** (1 + 7 i / (N - 1)); base_scale * 0.4 when N == 1."""
    if num_workers < 1:
        raise ValueError(f"num_workers: expected >= 1, got {num_workers}")
    if not 0 <= worker_index < num_workers:
        raise ValueError(f"worker_index: expected 0 <= i < {num_workers}, got {worker_index}")
    if num_workers == 1:
        return float(base_scale) * 0.4
    return float(base_scale) * 0.4 ** (1.0 + 7.0 * worker_index / (num_workers - 1))


def per_worker_steps(total_steps: int, num_workers: int, least: int = 0) -> int:
    """A worker's share of an actor-wide step budget: ceil(total / N), at least `least`.

    actor.exploration_steps and actor.weight_sync_steps count env steps of the actor's N workers in all,
    so the random warm-up and the weights' lag (in env steps, hence in learner updates) do not grow with
    N. Counted per worker, as RLlib counts them, 30 workers took 30 times the random steps and acted on
    weights 30 times older than 2 did, and their critic diverged (issue 33, docs/experiments.md)."""
    if num_workers < 1:
        raise ValueError(f"num_workers: expected >= 1, got {num_workers}")
    if total_steps < 0:
        raise ValueError(f"total_steps: expected >= 0, got {total_steps}")
    return max(-(-int(total_steps) // int(num_workers)), int(least))


def weights_due(steps_since: int, seconds_since: float, every_steps: int, every_s: float | None) -> bool:
    """Whether a worker pulls weights now: after `every_steps` of its own env steps (its share of
    actor.weight_sync_steps) or, when `every_s` is set, `every_s` seconds (actor.weight_sync_s) since its
    last pull, whichever comes first."""
    return steps_since >= every_steps or (every_s is not None and seconds_since >= every_s)


class OUNoise:
    """Ornstein-Uhlenbeck noise x += theta * (-x) + sigma * N(0, 1); sample() returns scale * x."""

    def __init__(
        self,
        act_dim: int,
        theta: float = 0.15,
        sigma: float = 0.2,
        scale: float = 0.1,
        rng: np.random.Generator | None = None,
    ) -> None:
        if act_dim < 1:
            raise ValueError(f"act_dim: expected >= 1, got {act_dim}")
        for name, value in (("theta", theta), ("sigma", sigma), ("scale", scale)):
            if not (np.isfinite(value) and value >= 0):
                raise ValueError(f"{name}: expected a finite value >= 0, got {value}")
        self.act_dim, self.theta, self.sigma, self.scale = (
            int(act_dim),
            float(theta),
            float(sigma),
            float(scale),
        )
        self.rng = rng if rng is not None else np.random.default_rng()
        self.state = np.zeros(self.act_dim)

    def reset(self) -> None:
        """Back to zero, e.g. at the start of an episode."""
        self.state = np.zeros(self.act_dim)

    def sample(self) -> np.ndarray:
        """Advance one step and return the scaled noise as float32 [act_dim]."""
        self.state = (
            self.state - self.theta * self.state + self.sigma * self.rng.standard_normal(self.act_dim)
        )
        return (self.scale * self.state).astype(np.float32)


class GaussianNoise:
    """Independent N(0, scale^2) noise per step (the alternative to OU; no state to reset)."""

    def __init__(self, act_dim: int, scale: float = 0.1, rng: np.random.Generator | None = None) -> None:
        if act_dim < 1:
            raise ValueError(f"act_dim: expected >= 1, got {act_dim}")
        if not (np.isfinite(scale) and scale >= 0):
            raise ValueError(f"scale: expected a finite value >= 0, got {scale}")
        self.act_dim, self.scale = int(act_dim), float(scale)
        self.rng = rng if rng is not None else np.random.default_rng()

    def reset(self) -> None:
        """Nothing to reset (kept for the OUNoise interface)."""

    def sample(self) -> np.ndarray:
        return (self.scale * self.rng.standard_normal(self.act_dim)).astype(np.float32)


class FragmentBuffer:
    """Collects transition rows and hands them out in fragments of exactly size rows, as packed rows
    (shared.protocol.transitions.PackedColumns: what goes on the wire, so a fragment is encoded without a
    copy)."""

    def __init__(self, size: int) -> None:
        self._chunks = RowChunks(size)
        self.size = self._chunks.size
        self._obs_dim = 0

    @property
    def pending_rows(self) -> int:
        return self._chunks.rows

    def add(self, columns: dict[str, np.ndarray]) -> list[dict[str, np.ndarray]]:
        """Add rows; returns the full fragments now ready (possibly none)."""
        if num_rows(columns) == 0:
            return []
        # Packed into a new block: a caller reusing its arrays cannot change rows already queued.
        packed = pack_columns({k: np.asarray(v, dtype=np.float32) for k, v in columns.items()})
        self._obs_dim = packed.obs_dim
        return [PackedColumns(block, self._obs_dim) for block in self._chunks.add(packed.block)]

    def flush(self) -> dict[str, np.ndarray] | None:
        """The remaining rows (fewer than size), or None when empty."""
        rest = self._chunks.flush()
        return None if rest is None else PackedColumns(rest, self._obs_dim)
