"""The success pool's store: whole successful episodes, oldest dropped first; pure Python/numpy."""

from __future__ import annotations

from collections import deque
from typing import Any

import numpy as np


class EpisodeStore:
    """Holds up to `capacity_episodes` episodes and `capacity_transitions` transitions (FIFO)."""

    def __init__(self, capacity_episodes: int, capacity_transitions: int, seed: int = 0):
        if capacity_episodes < 1:
            raise ValueError(f"capacity_episodes must be >= 1, got {capacity_episodes}")
        if capacity_transitions < 1:
            raise ValueError(f"capacity_transitions must be >= 1, got {capacity_transitions}")
        self.capacity_episodes = capacity_episodes
        self.capacity_transitions = capacity_transitions
        self._episodes: deque[tuple[int, Any]] = deque()
        self._transitions = 0
        self._rng = np.random.default_rng(seed)
        self.added = 0
        self.evicted = 0
        self.sampled = 0

    def add(self, episode: Any, length: int) -> None:
        """Store one episode of `length` transitions, evicting the oldest beyond either capacity."""
        if length > self.capacity_transitions:
            raise ValueError(
                f"episode of {length} transitions exceeds pool capacity {self.capacity_transitions}"
            )
        self._episodes.append((length, episode))
        self._transitions += length
        self.added += 1
        while len(self._episodes) > self.capacity_episodes or self._transitions > self.capacity_transitions:
            old_len, _ = self._episodes.popleft()
            self._transitions -= old_len
            self.evicted += 1

    def sample(self) -> Any | None:
        """One episode chosen uniformly at random (None when empty)."""
        if not self._episodes:
            return None
        self.sampled += 1
        return self._episodes[int(self._rng.integers(len(self._episodes)))][1]

    def __len__(self) -> int:
        return len(self._episodes)

    @property
    def transitions(self) -> int:
        return self._transitions

    def stats(self) -> dict[str, int]:
        return {
            "episodes": len(self._episodes),
            "transitions": self._transitions,
            "added": self.added,
            "evicted": self.evicted,
            "sampled": self.sampled,
        }
