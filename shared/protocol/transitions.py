"""The transition columns every service agrees on; pure numpy, no transport."""

from __future__ import annotations

import functools

import numpy as np

# Where a stored transition came from (carried with every sample, see docs/protocol.md).
SOURCE_AGENT = 0
SOURCE_HUMAN = 1
SOURCE_POOL = 2
SOURCE_NAMES = {SOURCE_AGENT: "agent", SOURCE_HUMAN: "human_demo", SOURCE_POOL: "pool_demo"}

# n-step transitions: reward is the discounted n-step sum, discount is gamma**m for the m <= n steps
# actually taken, done is 1.0 when the episode terminated (not truncated) within those m steps.
COLUMNS = ("obs", "action", "reward", "next_obs", "done", "discount")


def column_shapes(obs_dim: int, act_dim: int) -> dict[str, tuple[int, ...]]:
    """Per-row shape of each column (the row axis is left out)."""
    return {
        "obs": (obs_dim,),
        "action": (act_dim,),
        "reward": (),
        "next_obs": (obs_dim,),
        "done": (),
        "discount": (),
    }


def empty_columns(obs_dim: int, act_dim: int, n: int = 0) -> dict[str, np.ndarray]:
    """Zero-filled float32 columns with n rows."""
    return {k: np.zeros((n, *s), dtype=np.float32) for k, s in column_shapes(obs_dim, act_dim).items()}


def random_columns(rng: np.random.Generator, obs_dim: int, act_dim: int, n: int, gamma: float = 0.99) -> dict:
    """n random transitions of the ranges der's receivers accept (shared.protocol.messages.out_of_range):
    observations and rewards standard normal, actions uniform in [-1, 1], done 1 in 20 times, the
    discount gamma**k for k in 1..3. For tests and benchmarks."""
    c = empty_columns(obs_dim, act_dim, n)
    for k in ("obs", "reward", "next_obs"):
        c[k][:] = rng.standard_normal(c[k].shape)
    c["action"][:] = rng.uniform(-1.0, 1.0, c["action"].shape)
    c["done"][:] = rng.random(n) < 0.05
    c["discount"][:] = gamma ** rng.integers(1, 4, n)
    return c


def concat_columns(parts: list[dict[str, np.ndarray]]) -> dict[str, np.ndarray]:
    """Concatenate column dicts row-wise."""
    return {k: np.concatenate([p[k] for p in parts], axis=0) for k in COLUMNS}


def num_rows(columns: dict[str, np.ndarray]) -> int:
    """Number of transitions held by a column dict."""
    return int(columns["reward"].shape[0])


# ---- packed rows: the six columns side by side in one float32 block --------------------------------
# On the wire (ExperienceFragment, SampleBatch) and in a replay shard's storage a transition is one row
# of width 2 * obs_dim + act_dim + 3, its columns in COLUMNS order. One block is one buffer to check,
# copy and gather, instead of six (docs/protocol.md, "Packed columns").
def row_width(obs_dim: int, act_dim: int) -> int:
    return 2 * obs_dim + act_dim + 3


def row_layout(obs_dim: int, act_dim: int) -> dict[str, tuple[int, int]]:
    """Each column's [start, stop) within a packed row."""
    out, at = {}, 0
    for k, tail in column_shapes(obs_dim, act_dim).items():
        width = tail[0] if tail else 1
        out[k] = (at, at + width)
        at += width
    return out


@functools.lru_cache(maxsize=64)
def _view_index(obs_dim: int, act_dim: int) -> tuple[tuple[str, int | slice], ...]:
    """Per column, what indexes its view in a block's row: a slice, or an int for a scalar column."""
    shapes = column_shapes(obs_dim, act_dim)
    return tuple((k, slice(a, b) if shapes[k] else a) for k, (a, b) in row_layout(obs_dim, act_dim).items())


class PackedColumns(dict):
    """Column dict whose arrays are views of one (rows, row_width) float32 `block` (packed rows)."""

    __slots__ = ("block", "obs_dim")

    def __init__(self, block: np.ndarray, obs_dim: int):
        super().__init__((k, block[:, i]) for k, i in _view_index(obs_dim, block.shape[1] - 2 * obs_dim - 3))
        self.block = block
        self.obs_dim = obs_dim


def pack_columns(columns: dict[str, np.ndarray]) -> PackedColumns:
    """The columns as packed rows (no copy when they are packed already). Every column must be a float32
    array of its row shape, all with the same rows: a ValueError names the first that is not."""
    if isinstance(columns, PackedColumns):
        return columns
    missing = [k for k in COLUMNS if k not in columns]
    if missing:
        raise ValueError(f"columns: missing {missing}")
    obs, act, reward = columns["obs"], columns["action"], columns["reward"]
    if not all(isinstance(a, np.ndarray) for a in (obs, act, reward)) or obs.ndim != 2 or act.ndim != 2:
        raise ValueError("columns: obs and action must be 2-D arrays, reward a 1-D array")
    n, obs_dim, act_dim = reward.shape[0], obs.shape[1], act.shape[1]
    shapes = _shapes(obs_dim, act_dim, n)
    for k in COLUMNS:
        a = columns[k]
        if not isinstance(a, np.ndarray) or a.dtype != np.float32 or a.shape != shapes[k]:
            what = f"{a.dtype} {a.shape}" if isinstance(a, np.ndarray) else type(a).__name__
            raise ValueError(f"columns.{k}: {what}, packed rows need float32 {shapes[k]}")
    block = np.empty((n, row_width(obs_dim, act_dim)), dtype=np.float32)
    for k, i in _view_index(obs_dim, act_dim):
        block[:, i] = columns[k]
    return PackedColumns(block, obs_dim)


@functools.lru_cache(maxsize=256)
def _shapes(obs_dim: int, act_dim: int, n: int) -> dict[str, tuple[int, ...]]:
    return {k: (n, *tail) for k, tail in column_shapes(obs_dim, act_dim).items()}


class RowChunks:
    """Collects blocks of rows (2-D arrays, in order) and hands them out in chunks of exactly `size` rows;
    `flush` gives the shorter rest. A worker's fragments (rollout.FragmentBuffer) and their stamps
    (debug.integrity) are cut by it, so fragment k's rows and stamps stay together."""

    def __init__(self, size: int) -> None:
        if int(size) != size or size < 1:
            raise ValueError(f"size: expected an integer >= 1, got {size}")
        self.size = int(size)
        self._parts: list[np.ndarray] = []
        self.rows = 0  # held, not yet handed out

    def add(self, block: np.ndarray) -> list[np.ndarray]:
        """Add rows; returns the full chunks now ready (possibly none), views of one merged block."""
        if len(block) == 0:
            return []
        self._parts.append(block)
        self.rows += len(block)
        if self.rows < self.size:
            return []
        merged = np.concatenate(self._parts) if len(self._parts) > 1 else self._parts[0]
        full = self.rows // self.size * self.size
        rest = merged[full:]
        self._parts, self.rows = ([rest] if len(rest) else []), len(rest)
        return [merged[i : i + self.size] for i in range(0, full, self.size)]

    def flush(self) -> np.ndarray | None:
        """The remaining rows (fewer than size), or None when there are none."""
        if not self._parts:
            return None
        rest = np.concatenate(self._parts) if len(self._parts) > 1 else self._parts[0]
        self._parts, self.rows = [], 0
        return rest
