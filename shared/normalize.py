"""Running observation mean/std (MeanStdFilter-style) that workers can update by sending deltas."""

from __future__ import annotations

from typing import Any

import numpy as np


def _as_batch(name: str, x: np.ndarray, dim: int) -> np.ndarray:
    """x as a float64 [n, dim] array; a single [dim] row is accepted. Rejects bad shapes and non-finite."""
    arr = np.asarray(x, dtype=np.float64)
    if arr.ndim == 1:
        arr = arr[None, :]
    if arr.ndim != 2 or arr.shape[1] != dim:
        raise ValueError(f"{name}: expected shape [n, {dim}] or [{dim}], got {tuple(np.shape(x))}")
    if not np.all(np.isfinite(arr)):
        raise ValueError(f"{name}: contains non-finite values")
    return arr


def _vector(name: str, x: Any, dim: int) -> np.ndarray:
    arr = np.asarray(x, dtype=np.float64)
    if arr.shape != (dim,):
        raise ValueError(f"{name}: expected shape ({dim},), got {arr.shape}")
    if not np.all(np.isfinite(arr)):
        raise ValueError(f"{name}: contains non-finite values")
    return arr


def _count(name: str, x: Any) -> int:
    try:
        value = int(x)
    except (TypeError, ValueError, OverflowError):
        raise ValueError(f"{name}: expected a non-negative integer, got {x!r}") from None
    if value != x or value < 0:
        raise ValueError(f"{name}: expected a non-negative integer, got {x!r}")
    return value


# The largest |observation| a summary may describe: finite is not plausible. A worker's mean of 1e300
# passed a finite check, its merge overflowed the running m2 to inf, and the run trained on zeros from
# then on (issue 36). Robot tasks' forces, torques and positions sit many orders below this.
OBS_MAX_ABS = 1e6
MAX_COUNT = 2**53  # counts beyond float64's exact integers (about 9e15 observations) are not real


def checked_moments(dim: int, count: Any, mean: Any, m2: Any,
                    max_abs: float = OBS_MAX_ABS) -> tuple[int, np.ndarray, np.ndarray]:  # fmt: skip
    """A (count, mean, m2) summary from elsewhere as arrays, or ValueError naming the bad field and the
    limit: a mean beyond +-max_abs, or a variance (m2 / count) beyond max_abs^2, is implausible."""
    count = _count("count", count)
    if count > MAX_COUNT:
        raise ValueError(f"count: {count:.3g} is beyond the plausible {MAX_COUNT}")
    mean, m2 = _vector("mean", mean, dim), _vector("m2", m2, dim)
    if np.any(m2 < 0):
        raise ValueError("m2: sums of squared deviations must be >= 0")
    if count == 0 and (np.any(mean != 0) or np.any(m2 != 0)):
        raise ValueError("mean, m2: a summary of 0 observations must be all zeros")
    if np.any(np.abs(mean) > max_abs):
        i = int(np.argmax(np.abs(mean)))
        raise ValueError(f"mean[{i}]: {mean[i]:.3g} is beyond the plausible +-{max_abs:g}")
    if count > 0 and np.any(m2 / count > max_abs**2):
        i = int(np.argmax(m2))
        raise ValueError(f"m2[{i}]: a variance of {m2[i] / count:.3g} is beyond the plausible {max_abs**2:g}")
    return count, mean, m2


def batch_moments(batch: np.ndarray) -> tuple[int, np.ndarray, np.ndarray]:
    """(count, mean, m2) of a [n, dim] float64 batch; m2 is the sum of squared deviations."""
    n = batch.shape[0]
    if n == 0:
        return 0, np.zeros(batch.shape[1]), np.zeros(batch.shape[1])
    mean = batch.mean(axis=0)
    return n, mean, ((batch - mean) ** 2).sum(axis=0)


def merge_moments(
    a: tuple[int, np.ndarray, np.ndarray], b: tuple[int, np.ndarray, np.ndarray]
) -> tuple[int, np.ndarray, np.ndarray]:
    """Chan et al. (1979) parallel combination of two (count, mean, m2) summaries."""
    na, mean_a, m2_a = a
    nb, mean_b, m2_b = b
    if nb == 0:
        return na, mean_a.copy(), m2_a.copy()
    if na == 0:
        return nb, mean_b.copy(), m2_b.copy()
    n = na + nb
    delta = mean_b - mean_a
    mean = mean_a + delta * (nb / n)
    m2 = m2_a + m2_b + delta**2 * (na * nb / n)
    return n, mean, m2


class RunningMeanStd:
    """Per-dimension running mean and (population) variance; normalize() clips to +-clip."""

    def __init__(self, dim: int, clip: float = 5.0, eps: float = 1e-8) -> None:
        if dim < 1:
            raise ValueError(f"dim: expected >= 1, got {dim}")
        if not (np.isfinite(clip) and clip > 0):
            raise ValueError(f"clip: expected a finite value > 0, got {clip}")
        if not (np.isfinite(eps) and eps >= 0):
            raise ValueError(f"eps: expected a finite value >= 0, got {eps}")
        self.dim, self.clip, self.eps = int(dim), float(clip), float(eps)
        self.count = 0
        self.mean = np.zeros(self.dim)
        self.m2 = np.zeros(self.dim)

    @property
    def var(self) -> np.ndarray:
        """Population variance; 1 before any data so normalize() is the identity (up to clipping)."""
        return self.m2 / self.count if self.count > 0 else np.ones(self.dim)

    @property
    def std(self) -> np.ndarray:
        return np.sqrt(self.var + self.eps)

    def update(self, batch: np.ndarray) -> None:
        """Fold a [n, dim] batch (or one [dim] row) into the statistics."""
        self._fold(batch_moments(_as_batch("batch", batch, self.dim)))

    def merge(self, count: int, mean: np.ndarray, m2: np.ndarray) -> None:
        """Fold in a summary from elsewhere (e.g. a worker's ObsStatsAccumulator.take()); ValueError, and
        the statistics unchanged, for one that is implausible or would leave them non-finite."""
        self._fold(checked_moments(self.dim, count, mean, m2))

    def _fold(self, other: tuple[int, np.ndarray, np.ndarray]) -> None:
        with np.errstate(over="ignore", invalid="ignore"):
            count, mean, m2 = merge_moments((self.count, self.mean, self.m2), other)
        if not (np.all(np.isfinite(mean)) and np.all(np.isfinite(m2))):
            raise ValueError("mean, m2: folding them in would leave the normaliser non-finite; refused")
        self.count, self.mean, self.m2 = count, mean, m2

    def normalize(self, x: np.ndarray) -> np.ndarray:
        """(x - mean) / sqrt(var + eps), clipped to +-clip, as float32; any leading shape [..., dim]."""
        arr = np.asarray(x, dtype=np.float64)
        if arr.shape[-1:] != (self.dim,):
            raise ValueError(f"x: expected last axis of size {self.dim}, got shape {arr.shape}")
        return normalize_with(arr, self.mean, self.std, self.clip)

    def to_dict(self) -> dict[str, Any]:
        """Plain-python snapshot (lists and numbers), e.g. for checkpoints or a weights message."""
        return {
            "dim": self.dim,
            "clip": self.clip,
            "eps": self.eps,
            "count": self.count,
            "mean": self.mean.tolist(),
            "m2": self.m2.tolist(),
        }

    @classmethod
    def from_dict(cls, data: dict[str, Any]) -> RunningMeanStd:
        """Inverse of to_dict; lists or numpy arrays are accepted for mean and m2."""
        for key in ("dim", "count", "mean", "m2"):
            if key not in data:
                raise ValueError(f"{key}: missing from running mean/std state")
        rms = cls(int(data["dim"]), clip=float(data.get("clip", 5.0)), eps=float(data.get("eps", 1e-8)))
        rms.merge(data["count"], data["mean"], data["m2"])
        return rms


class ObsStatsAccumulator:
    """Worker-side statistics since the last take(); the learner merges them into its RunningMeanStd."""

    def __init__(self, dim: int) -> None:
        if dim < 1:
            raise ValueError(f"dim: expected >= 1, got {dim}")
        self.dim = int(dim)
        self._reset()

    def _reset(self) -> None:
        self.count, self._mean, self._m2 = 0, np.zeros(self.dim), np.zeros(self.dim)

    def add(self, obs: np.ndarray) -> None:
        """Add one observation [dim] or a batch [n, dim]."""
        batch = _as_batch("obs", obs, self.dim)
        self.count, self._mean, self._m2 = merge_moments(
            (self.count, self._mean, self._m2), batch_moments(batch)
        )

    def take(self) -> tuple[int, np.ndarray, np.ndarray]:
        """(count, mean, m2) accumulated since the last take, then reset."""
        out = (self.count, self._mean, self._m2)
        self._reset()
        return out


def normalize_with(x: np.ndarray, mean: np.ndarray, std: np.ndarray, clip: float) -> np.ndarray:
    """clip((x - mean) / std, -clip, clip) in float64, as float32: what `RunningMeanStd.normalize` does
    with given statistics (the learner's feeder process gets them from the trainer)."""
    return np.clip((np.asarray(x, dtype=np.float64) - mean) / std, -clip, clip).astype(np.float32)
