"""Sum tree (with a min tree beside it) for proportional prioritized replay; loops compiled with numba.

Why an 8-ary tree of compiled loops: the tree (~6 MB for a 333,333-slot shard) is far larger than L2,
so an update or a search costs about one cache miss per level it touches. Eight children per node
make 7 levels instead of a binary tree's 19, and the 8 child sums (or minima) of a node share one
64-byte line. The loops are compiled because numpy pays a few ufunc calls per level plus an np.unique
for the last-duplicate-wins rule (~100-150 us per 512-leaf update), where one compiled pass does the
same in ~40 us. docs/benchmarks.md has the figures against cpprb and the first-call compile cost.
"""

from __future__ import annotations

import math

import numpy as np

from shared.compiled import jit

FANOUT = 8  # children per node: FANOUT float64 sums fill one 64-byte cache line
_SHIFT = 3  # log2(FANOUT)
_LANE = FANOUT - 1


@jit
def _valid_updates(idx, val, capacity):  # pragma: no cover - compiled
    """True when every index lies in [0, capacity) and every value is finite and >= 0."""
    for i in range(idx.size):
        v = val[i]
        if idx[i] < 0 or idx[i] >= capacity or not (v >= 0.0) or v == np.inf:
            return False
    return True


@jit
def _set_leaf(t, leaf_row, i, v, cur, m):  # pragma: no cover - compiled
    """Write leaf i; queue its parent unless the value is unchanged. Returns the queue length."""
    v = v + 0.0  # -0.0 -> 0.0
    r = leaf_row + (i >> _SHIFT)
    c = i & _LANE
    if t[r, c] != v:
        t[r, c] = v
        t[r, FANOUT + c] = v if v > 0.0 else np.inf
        cur[m] = i >> _SHIFT
        m += 1
    return m


@jit
def _propagate(t, level_row, cur, m):  # pragma: no cover - compiled
    """Recompute the m queued parents of the leaves (cur) from their children, level by level to the root.

    Level by level, so every child is final before its parent is recomputed. A node whose recomputed
    sum and min equal its stored ones queues nothing: every node above it is then already consistent.
    That also drops the repeats of a node queued by several children (later visits find no change),
    so each level queues at most one entry per changed node and no dedup pass is needed.
    """
    nxt = np.empty(max(m, 1), dtype=np.int64)
    level = level_row.size - 2
    while m > 0 and level >= 0:
        child_row = level_row[level + 1]
        row = level_row[level]
        k = 0
        for j in range(m):
            p = cur[j]
            cr = child_row + p
            s = 0.0
            mn = np.inf
            for c in range(FANOUT):
                s += t[cr, c]
                x = t[cr, FANOUT + c]
                if x < mn:
                    mn = x
            r = row + (p >> _SHIFT)
            c = p & _LANE
            if s != t[r, c] or mn != t[r, FANOUT + c]:
                t[r, c] = s
                t[r, FANOUT + c] = mn
                nxt[k] = p >> _SHIFT
                k += 1
        cur, nxt = nxt, cur
        m = k
        level -= 1


@jit
def _apply_updates(t, level_row, idx, val):  # pragma: no cover - compiled
    """leaves[idx] = val in order (so a repeated index keeps its last value), then the parents."""
    cur = np.empty(max(idx.size, 1), dtype=np.int64)
    leaf_row = level_row[level_row.size - 1]
    m = 0
    for i in range(idx.size):
        m = _set_leaf(t, leaf_row, idx[i], val[i], cur, m)
    _propagate(t, level_row, cur, m)


@jit
def _fill_range(t, level_row, start, stop, value):  # pragma: no cover - compiled
    """leaves[start:stop] = value, then the parents."""
    cur = np.empty(max(stop - start, 1), dtype=np.int64)
    leaf_row = level_row[level_row.size - 1]
    m = 0
    for i in range(start, stop):
        m = _set_leaf(t, leaf_row, i, value, cur, m)
    _propagate(t, level_row, cur, m)


@jit
def _update_live(t, level_row, slot_uid, idx, uid, prio, eps, alpha):  # pragma: no cover - compiled
    """The replay shard's priority update in one pass: where slot_uid[idx] == uid (!= -1), set the leaf to
    (prio + eps) ** alpha, the last duplicate winning. Returns (status, applied, max of prio + eps):
    status 0 done; 1 an index outside the tree, 2 a priority NaN, inf or < 0 (nothing applied)."""
    n = idx.size
    for i in range(n):
        if idx[i] < 0 or idx[i] >= slot_uid.size:
            return 1, 0, 0.0
    for i in range(n):
        if not (prio[i] >= 0.0) or prio[i] == np.inf:
            return 2, 0, 0.0
    cur = np.empty(max(n, 1), dtype=np.int64)
    leaf_row = level_row[level_row.size - 1]
    m = 0
    applied = 0
    pmax = 0.0
    for i in range(n):
        if uid[i] == -1 or slot_uid[idx[i]] != uid[i]:
            continue
        p = prio[i] + eps
        if alpha == 0.5:
            v = np.sqrt(p)
        elif alpha == 1.0:
            v = p
        else:
            v = p**alpha
        m = _set_leaf(t, leaf_row, idx[i], v, cur, m)
        applied += 1
        if p > pmax:
            pmax = p
    _propagate(t, level_row, cur, m)
    return 0, applied, pmax


@jit
def _descend_into(t, level_row, prefix, out):  # pragma: no cover - compiled
    """out[i] = the leaf for the finite prefix[i]: pass child j while the prefix left is >= its sum.

    Level-major over the batch so the loads of independent descents overlap. A descent that enters an
    empty subtree (a prefix at or past the right edge after float rounding, or below 0) is redone with
    the guarded rule: pass only non-empty children; a prefix below the first one enters it, one past
    the last enters that last one and from there on always the last non-empty child.
    """
    n = prefix.size
    depth = level_row.size - 1
    nodes = np.zeros(n, dtype=np.int64)
    remaining = prefix.copy()
    empty = np.zeros(n, dtype=np.bool_)
    for level in range(depth):
        child_row = level_row[level + 1]
        for i in range(n):
            if empty[i]:
                continue
            row = child_row + nodes[i]
            r = remaining[i]
            j = 0
            while j < _LANE and r >= t[row, j]:
                r -= t[row, j]
                j += 1
            empty[i] = t[row, j] <= 0.0
            remaining[i] = r
            nodes[i] = (nodes[i] << _SHIFT) + j
    for i in range(n):
        if not empty[i]:
            out[i] = nodes[i]
            continue
        node = 0
        r = prefix[i]
        clamp = False
        for level in range(depth):
            row = level_row[level + 1] + node
            chosen = -1
            last = -1
            for j in range(FANOUT):
                s = t[row, j]
                if s > 0.0:
                    if not clamp and r < s:
                        chosen = j
                        break
                    last = j
                    r -= s
            if chosen < 0:
                chosen = last
                clamp = True
            node = (node << _SHIFT) + chosen
        out[i] = node


@jit
def _descend(t, level_row, prefix, out):  # pragma: no cover - compiled
    """find_prefixsum's kernel: False (out untouched) when a prefix is not finite."""
    for i in range(prefix.size):
        if not np.isfinite(prefix[i]):
            return False
    _descend_into(t, level_row, prefix, out)
    return True


@jit
def _stratified(t, level_row, u, beta, idx, prob, weight):  # pragma: no cover - compiled
    """Proportional stratified sample: prefix i = (i + u[i]) * total / n, its leaf, P(leaf) = leaf / total
    and the IS weight (leaf / min leaf) ** -beta, i.e. (N P(i))^-beta over its largest possible value."""
    n = u.size
    total = t[0, 0]
    segment = total / n
    prefix = np.empty(n, dtype=np.float64)
    for i in range(n):
        prefix[i] = (i + u[i]) * segment
    _descend_into(t, level_row, prefix, idx)
    lo = t[0, FANOUT]
    leaf_row = level_row[level_row.size - 1]
    for i in range(n):
        leaf = t[leaf_row + (idx[i] >> _SHIFT), idx[i] & _LANE]
        prob[i] = leaf / total
        weight[i] = (leaf / lo) ** (-beta)


class SumTree:
    """Sums and minima of non-negative leaf values over a fixed capacity, updated and searched in batches.

    Layout: an 8-ary tree stored level by level, the root level 0 and the leaves level D. Level l has
    n_l = ceil(n_{l+1} / 8) nodes (n_D = capacity, n_0 = 1); node i of level l has the children
    8i .. 8i+7 of level l+1. `_nodes` (float64, 64-byte aligned) holds one row per block of 8 siblings,
    [8 sums | 8 minima]: node i of level l is lane i % 8 of row `_level_row[l] + i // 8`, so the
    children of node i are exactly row `_level_row[l + 1] + i`. Padding lanes past n_l stay sum 0 and
    min +inf. Parents are always recomputed from their children (never by adding deltas), so no
    rounding drift accumulates however many updates are made.
    """

    def __init__(self, capacity: int) -> None:
        if int(capacity) != capacity or capacity < 1:
            raise ValueError(f"SumTree capacity must be a positive integer, got {capacity!r}")
        self.capacity = int(capacity)
        sizes = [self.capacity]
        while sizes[-1] > 1:
            sizes.append(-(-sizes[-1] // FANOUT))
        blocks = [-(-n // FANOUT) for n in reversed(sizes)]  # root level first
        self._level_row = np.cumsum([0, *blocks[:-1]]).astype(np.int64)
        self._leaf_row = int(self._level_row[-1])
        rows = sum(blocks)
        # 64-byte aligned rows, so a block's 8 sums are one cache line and its 8 minima the next.
        buf = np.zeros(rows * 2 * FANOUT + 8, dtype=np.float64)
        start = (-buf.ctypes.data % 64) // 8
        self._nodes = buf[start : start + rows * 2 * FANOUT].reshape(rows, 2 * FANOUT)
        # Min over leaves with value > 0; a zero (empty) leaf counts as +inf so it never is the minimum.
        self._nodes[:, FANOUT:] = np.inf

    def update(self, indices: np.ndarray, values: np.ndarray) -> None:
        """Set leaves[indices] = values; with duplicate indices the last one wins."""
        idx = np.asarray(indices, dtype=np.int64).reshape(-1)
        val = np.asarray(values, dtype=np.float64).reshape(-1)
        if idx.shape != val.shape:
            raise ValueError(f"SumTree.update: {idx.size} indices but {val.size} values")
        if idx.size == 0:
            return
        if not _valid_updates(idx, val, self.capacity):
            self._raise_invalid(idx, val)
        _apply_updates(self._nodes, self._level_row, idx, val)

    def _raise_invalid(self, idx: np.ndarray, val: np.ndarray) -> None:
        # Slow path, only after the compiled check failed: name the first offence, indices first.
        if idx.min() < 0 or idx.max() >= self.capacity:
            bad = idx[(idx < 0) | (idx >= self.capacity)][0]
            raise ValueError(f"SumTree.update: index {bad} outside [0, {self.capacity})")
        if not np.isfinite(val).all():
            raise ValueError(f"SumTree.update: values must be finite, got {val[~np.isfinite(val)][0]}")
        raise ValueError(f"SumTree.update: values must be >= 0, got {val.min()}")

    def total(self) -> float:
        """Sum of all leaves."""
        return float(self._nodes[0, 0])

    def min(self) -> float:
        """Smallest leaf value > 0, or +inf when every leaf is 0."""
        return float(self._nodes[0, FANOUT])

    def values(self, indices: np.ndarray) -> np.ndarray:
        """Leaf values at indices (float64 copy)."""
        idx = np.asarray(indices, dtype=np.int64)
        if idx.size and (idx.min() < 0 or idx.max() >= self.capacity):
            raise ValueError(f"SumTree.values: indices must lie in [0, {self.capacity})")
        return self._nodes[self._leaf_row + (idx >> _SHIFT), idx & _LANE]

    def find_prefixsum(self, prefix: np.ndarray) -> np.ndarray:
        """For each prefix, the leaf i with cumsum[i-1] <= prefix < cumsum[i] (int64); never a zero leaf.

        Prefixes outside [0, total) are clamped to the first / last non-zero leaf, which also guards the
        right edge against float rounding (a prefix equal to the total, or a subtree sum a few ulps
        larger than the search value expected).
        """
        if self._nodes[0, 0] <= 0:
            raise ValueError("SumTree.find_prefixsum: total is 0, nothing to find")
        prefix = np.asarray(prefix, dtype=np.float64)
        out = np.empty(prefix.shape, dtype=np.int64)
        if not _descend(self._nodes, self._level_row, prefix.reshape(-1), out.reshape(-1)):
            raise ValueError("SumTree.find_prefixsum: prefixes must be finite")
        return out

    # ------------------------------------------------------------------- for ReplayShard's hot path
    def _sample(self, u: np.ndarray, beta: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Stratified sample for uniforms u in [0, 1): (leaves, probabilities, float32 IS weights).

        The same leaves as find_prefixsum((arange(n) + u) * total / n), in one compiled pass.
        """
        if self._nodes[0, 0] <= 0:
            raise ValueError("SumTree._sample: total is 0, nothing to sample")
        n = u.size
        idx = np.empty(n, dtype=np.int64)
        prob = np.empty(n, dtype=np.float64)
        weight = np.empty(n, dtype=np.float32)
        if n:
            _stratified(self._nodes, self._level_row, u, float(beta), idx, prob, weight)
        return idx, prob, weight

    def _fill(self, start: int, stop: int, value: float) -> None:
        """leaves[start:stop] = value: update() for a contiguous run of one value (an insert)."""
        if not 0 <= start <= stop <= self.capacity:
            raise ValueError(f"SumTree._fill: [{start}, {stop}) is not within [0, {self.capacity})")
        if not (math.isfinite(value) and value >= 0):
            raise ValueError(f"SumTree._fill: value must be finite and >= 0, got {value}")
        _fill_range(self._nodes, self._level_row, start, stop, float(value))

    def _update_live(
        self, slot_uid: np.ndarray, idx: np.ndarray, uid: np.ndarray, prio: np.ndarray, eps: float,
        alpha: float,
    ) -> tuple[int, int, float]:  # fmt: skip
        """leaf[idx] = (prio + eps) ** alpha where slot_uid[idx] == uid != -1; see _update_live (kernel)."""
        if slot_uid.shape != (self.capacity,):
            raise ValueError(f"SumTree._update_live: slot_uid must hold one uid per leaf ({self.capacity})")
        status, applied, pmax = _update_live(
            self._nodes, self._level_row, slot_uid, idx, uid, prio, float(eps), float(alpha)
        )
        return int(status), int(applied), float(pmax)
