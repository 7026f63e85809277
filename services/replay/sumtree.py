"""Vectorised sum tree (with a min tree beside it) for proportional prioritized replay; pure numpy."""

from __future__ import annotations

import numpy as np


class SumTree:
    """Sums and minima of non-negative leaf values over a fixed capacity, updated and searched in batches.

    Layout: a complete binary tree in one array, root at 1, node i has children 2i and 2i+1, leaves at
    [size, size + capacity) where size is the next power of two >= capacity (padding leaves stay 0).
    Parents are always recomputed from their children (never by adding deltas), so no rounding drift
    accumulates however many updates are made.
    """

    def __init__(self, capacity: int) -> None:
        if int(capacity) != capacity or capacity < 1:
            raise ValueError(f"SumTree capacity must be a positive integer, got {capacity!r}")
        self.capacity = int(capacity)
        self._size = 1 << max(0, (self.capacity - 1).bit_length())
        self._sum = np.zeros(2 * self._size, dtype=np.float64)
        # Min over leaves with value > 0; a zero (empty) leaf counts as +inf so it never is the minimum.
        self._min = np.full(2 * self._size, np.inf, dtype=np.float64)

    def update(self, indices: np.ndarray, values: np.ndarray) -> None:
        """Set leaves[indices] = values; with duplicate indices the last one wins."""
        idx = np.asarray(indices, dtype=np.int64).reshape(-1)
        val = np.asarray(values, dtype=np.float64).reshape(-1)
        if idx.shape != val.shape:
            raise ValueError(f"SumTree.update: {idx.size} indices but {val.size} values")
        if idx.size == 0:
            return
        if idx.min() < 0 or idx.max() >= self.capacity:
            bad = idx[(idx < 0) | (idx >= self.capacity)][0]
            raise ValueError(f"SumTree.update: index {bad} outside [0, {self.capacity})")
        if not np.isfinite(val).all():
            raise ValueError(f"SumTree.update: values must be finite, got {val[~np.isfinite(val)][0]}")
        if val.min() < 0:
            raise ValueError(f"SumTree.update: values must be >= 0, got {val.min()}")
        # Fancy assignment order for repeated indices is not guaranteed by numpy: keep the last explicitly.
        if idx.size > 1:
            rev_unique, rev_first = np.unique(idx[::-1], return_index=True)
            idx, val = rev_unique, val[::-1][rev_first]
        nodes = idx + self._size
        self._sum[nodes] = val
        self._min[nodes] = np.where(val > 0, val, np.inf)
        # Level by level up to the root. Recomputing a parent from its children is idempotent, so repeated
        # parents would be harmless; they are dropped anyway (nodes stay sorted after np.unique) to save
        # work near the root where many leaves share a parent.
        nodes = nodes >> 1
        while nodes[0] >= 1:
            if nodes.size > 1:
                nodes = nodes[np.concatenate(([True], nodes[1:] != nodes[:-1]))]
            left = nodes << 1
            right = left + 1
            self._sum[nodes] = self._sum.take(left) + self._sum.take(right)
            self._min[nodes] = np.minimum(self._min.take(left), self._min.take(right))
            nodes = nodes >> 1

    def total(self) -> float:
        """Sum of all leaves."""
        return float(self._sum[1])

    def min(self) -> float:
        """Smallest leaf value > 0, or +inf when every leaf is 0."""
        return float(self._min[1])

    def values(self, indices: np.ndarray) -> np.ndarray:
        """Leaf values at indices (float64 copy)."""
        idx = np.asarray(indices, dtype=np.int64)
        if idx.size and (idx.min() < 0 or idx.max() >= self.capacity):
            raise ValueError(f"SumTree.values: indices must lie in [0, {self.capacity})")
        return self._sum[idx + self._size]

    def find_prefixsum(self, prefix: np.ndarray) -> np.ndarray:
        """For each prefix, the leaf i with cumsum[i-1] <= prefix < cumsum[i] (int64); never a zero leaf.

        Prefixes outside [0, total) are clamped to the first / last non-zero leaf, which also guards the
        right edge against float rounding (a prefix equal to the total, or a subtree sum a few ulps
        larger than the search value expected).
        """
        if self._sum[1] <= 0:
            raise ValueError("SumTree.find_prefixsum: total is 0, nothing to find")
        prefix = np.asarray(prefix, dtype=np.float64)
        if not np.isfinite(prefix).all():
            raise ValueError("SumTree.find_prefixsum: prefixes must be finite")
        leaves = self._descend(prefix, guarded=False)
        # Rare: a prefix at or past the right edge (float rounding) or below 0 can end on a zero leaf;
        # redo those with the guarded descent that never enters an empty subtree.
        bad = self._sum.take(leaves + self._size) <= 0
        if bad.any():
            leaves[bad] = self._descend(prefix[bad], guarded=True)
        return leaves

    def _descend(self, prefix: np.ndarray, guarded: bool) -> np.ndarray:
        remaining = prefix.copy()
        nodes = np.ones(remaining.shape, dtype=np.int64)
        while nodes.size and nodes.flat[0] < self._size:
            left = nodes << 1
            left_sum = self._sum.take(left)
            go_right = remaining >= left_sum
            if guarded:
                # Enter only non-empty subtrees: a non-zero parent always has a non-zero child.
                go_right = (go_right & (self._sum.take(left + 1) > 0)) | (left_sum <= 0)
            remaining -= left_sum * go_right
            nodes = left + go_right
        return nodes - self._size
