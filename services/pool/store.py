"""The success pool's store: whole successful episodes, oldest dropped first; pure Python/numpy."""

from __future__ import annotations

import json
from collections import deque
from typing import Any

import numpy as np


class EpisodeStore:
    """Holds up to `capacity_episodes` episodes, `capacity_transitions` transitions and `capacity_bytes`
    bytes of stored episodes (FIFO: the oldest go first when any bound is passed)."""

    STATE_FORMAT = 1

    def __init__(
        self,
        capacity_episodes: int,
        capacity_transitions: int,
        seed: int = 0,
        capacity_bytes: int | None = None,
    ):
        if capacity_episodes < 1:
            raise ValueError(f"capacity_episodes must be >= 1, got {capacity_episodes}")
        if capacity_transitions < 1:
            raise ValueError(f"capacity_transitions must be >= 1, got {capacity_transitions}")
        if capacity_bytes is not None and capacity_bytes < 1:
            raise ValueError(f"capacity_bytes must be >= 1, got {capacity_bytes}")
        self.capacity_episodes = capacity_episodes
        self.capacity_transitions = capacity_transitions
        self.capacity_bytes = capacity_bytes
        self._episodes: deque[tuple[int, bytes]] = deque()
        self._transitions = 0
        self._bytes = 0
        self._rng = np.random.default_rng(seed)
        self.added = 0
        self.evicted = 0
        self.sampled = 0

    def _over(self) -> bool:
        return (
            len(self._episodes) > self.capacity_episodes
            or self._transitions > self.capacity_transitions
            or (self.capacity_bytes is not None and self._bytes > self.capacity_bytes)
        )

    def add(self, episode: bytes, length: int) -> None:
        """Store one episode (its wire bytes) of `length` transitions, evicting the oldest beyond a bound."""
        if length > self.capacity_transitions:
            raise ValueError(
                f"episode of {length} transitions exceeds pool capacity {self.capacity_transitions}"
            )
        if self.capacity_bytes is not None and len(episode) > self.capacity_bytes:
            raise ValueError(
                f"episode of {len(episode)} bytes exceeds pool capacity_bytes {self.capacity_bytes}"
            )
        self._episodes.append((length, episode))
        self._transitions += length
        self._bytes += len(episode)
        self.added += 1
        while self._over():
            old_len, old = self._episodes.popleft()
            self._transitions -= old_len
            self._bytes -= len(old)
            self.evicted += 1

    def sample(self) -> bytes | None:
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

    @property
    def nbytes(self) -> int:
        return self._bytes

    def stats(self) -> dict[str, int]:
        return {
            "episodes": len(self._episodes),
            "transitions": self._transitions,
            "bytes": self._bytes,
            "added": self.added,
            "evicted": self.evicted,
            "sampled": self.sampled,
        }

    # ---- checkpoints -------------------------------------------------------------------------------
    def state_dict(self) -> tuple[dict[str, Any], dict[str, np.ndarray]]:
        """(meta, arrays): the episodes' bytes back to back, their lengths, counters and the RNG."""
        sizes = np.array([len(e) for _, e in self._episodes], dtype=np.int64)
        lengths = np.array([n for n, _ in self._episodes], dtype=np.int64)
        # A read-only view of one join: one transient copy of the episodes per checkpoint, not two (each
        # is megabytes; glibc's heap keeps such buffers after they are freed, see docs/benchmarks.md).
        blob = np.frombuffer(b"".join(e for _, e in self._episodes), dtype=np.uint8)
        meta = {
            "format": self.STATE_FORMAT,
            "added": self.added,
            "evicted": self.evicted,
            "sampled": self.sampled,
            "rng": json.dumps(self._rng.bit_generator.state),
        }
        return meta, {"blob": blob, "sizes": sizes, "lengths": lengths}

    def load_state_dict(self, meta: dict[str, Any], arrays: dict[str, np.ndarray]) -> None:
        """Restore into this empty store; episodes beyond today's capacities are evicted (counted)."""
        if self._episodes:
            raise ValueError("load_state_dict needs an empty store")
        if meta.get("format") != self.STATE_FORMAT:
            raise ValueError(
                f"pool state format {meta.get('format')!r}, this build reads {self.STATE_FORMAT}"
            )
        sizes, lengths, blob = arrays["sizes"], arrays["lengths"], arrays["blob"]
        if (
            sizes.shape != lengths.shape
            or int(sizes.sum()) != blob.size
            or (sizes < 0).any()
            or (lengths < 1).any()
        ):
            raise ValueError(
                f"pool state: {sizes.size} sizes summing to {int(sizes.sum())} "
                f"for a blob of {blob.size} bytes"
            )
        raw = blob.tobytes()
        pos = 0
        for size, length in zip(sizes.tolist(), lengths.tolist(), strict=True):
            self.add(raw[pos : pos + size], int(length))
            pos += size
        self.added = int(meta["added"])
        self.evicted += int(meta["evicted"])
        self.sampled = int(meta["sampled"])
        self._rng.bit_generator.state = json.loads(meta["rng"])
