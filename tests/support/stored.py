"""What the services stored, read back from their newest checkpoint on disk (after they stopped)."""

from __future__ import annotations

from pathlib import Path
from typing import Any

from shared.bus.delivery import Dedup
from shared.service.persist import StateDir, read_checkpoint


def newest_state(run_dir: Path, name: str) -> dict[str, Any]:
    """The metadata of service `name`'s newest checkpoint (replay-K, pool-0) under the run's state/."""
    s = StateDir(run_dir / "state" / name, name)
    _, path = max(s.files("ckpt").items())
    meta, _ = read_checkpoint(path)
    return meta


def stored_counts(meta: dict[str, Any]) -> dict[tuple[str, str], int]:
    """Messages stored per (sender, incarnation), by the service's de-duplication record."""
    return Dedup.from_state(meta["dedup"]).stored


def seqs(meta: dict[str, Any]) -> set[tuple[str, str, int]]:
    """Every (sender, incarnation, seq) the service recorded as stored."""
    return {(s, i, q) for (s, i), ss in Dedup.from_state(meta["dedup"]).recorded().items() for q in ss}
