"""The learner's files in the run directory: torch checkpoints, the weights-version lease, summary.json.

Resume (`der-learner --resume`, `der run --resume`) loads the newest learner checkpoint that loads:
`latest.pt` (written at every iteration close) or `final.pt` (at stop), whichever is further on, falling
back to the newest `iter_*.pt` when both are damaged.
"""

from __future__ import annotations

import json
import logging
import os
from pathlib import Path
from typing import Any

import torch

from services.learner.algorithms.base import OffPolicyLearner
from shared.config import RunConfig
from shared.normalize import RunningMeanStd

log = logging.getLogger("der.learner.checkpoint")


def save_checkpoint(run_dir: Path, name: str, algo: OffPolicyLearner, norm: RunningMeanStd,
                    counters: dict[str, Any], cfg: RunConfig,
                    extra: dict[str, Any] | None = None) -> Path:  # fmt: skip
    """checkpoints/<name>.pt: networks, optimisers, targets, normaliser, counters, RNGs and the config.

    Written to a temp file, fsynced and renamed, so a crash never leaves a half-written checkpoint.
    """
    ckpt_dir = run_dir / "checkpoints"
    ckpt_dir.mkdir(parents=True, exist_ok=True)
    state = {
        "learner": algo.state_dict(),
        "normalizer": norm.to_dict(),
        "counters": dict(counters),
        "config": cfg.model_dump(mode="json"),
        **(extra or {}),
    }
    path = ckpt_dir / f"{name}.pt"
    tmp = path.with_suffix(".tmp")
    with open(tmp, "wb") as f:
        torch.save(state, f)
        f.flush()
        os.fsync(f.fileno())
    tmp.replace(path)
    return path


def learner_state(state: dict[str, Any]) -> dict[str, Any]:
    """The algorithm's part of a checkpoint (saved as "ddpg" before TD3 and SAC came)."""
    found = state.get("learner", state.get("ddpg"))
    return found if isinstance(found, dict) else {}


def _progress(state: dict[str, Any]) -> tuple[int, int, float]:
    c = state.get("counters", {})
    return (
        int(c.get("iteration", -1)),
        int(learner_state(state).get("updates", -1)),
        float(c.get("elapsed_s", 0)),
    )


def load_resume_state(run_dir: Path) -> tuple[Path, dict[str, Any], list[str]] | None:
    """(path, state, refused) of the checkpoint to resume from, or None when the run has none.

    `refused` names each file that could not be loaded and why; the next candidate is used then.
    """
    ckpt_dir = run_dir / "checkpoints"
    refused: list[str] = []
    loaded: list[tuple[Path, dict[str, Any]]] = []
    for name in ("latest.pt", "final.pt"):
        path = ckpt_dir / name
        if path.is_file():
            try:
                loaded.append((path, torch.load(path, map_location="cpu", weights_only=True)))
            except Exception as e:  # truncated or corrupt: torch raises several types
                refused.append(f"{path.name}: {type(e).__name__}: {e}")
    if not loaded:
        for path in sorted(ckpt_dir.glob("iter_*.pt"), reverse=True):
            try:
                loaded.append((path, torch.load(path, map_location="cpu", weights_only=True)))
                break
            except Exception as e:
                refused.append(f"{path.name}: {type(e).__name__}: {e}")
    for r in refused:
        log.warning("refused learner checkpoint %s", r)
    if not loaded:
        return None
    path, state = max(loaded, key=lambda x: _progress(x[1]))
    return path, state, refused


class VersionLease:
    """Weights versions that stay monotonic across learner restarts without a write per publish.

    The file holds a ceiling: every version handed out is below it. When the next version would reach
    it, the ceiling moves up by `block` (one small atomic write per `block` publishes). A restarted
    learner continues above the old ceiling, so no actor ever sees a version it already had.
    """

    def __init__(self, path: Path, block: int = 1000):
        self.path = path
        self.block = block
        self.ceiling = self._read()

    def _read(self) -> int:
        try:
            return int(self.path.read_text().strip())
        except FileNotFoundError:
            return 0
        except ValueError as e:
            raise ValueError(f"{self.path}: not a version number ({e})") from None

    def start_after(self, version: int) -> int:
        """The first version of this life: above every version an earlier life can have published."""
        return max(version, self.ceiling)

    def reserve(self, version: int) -> None:
        """Call before publishing `version`."""
        if version < self.ceiling:
            return
        self.ceiling = version + self.block
        self.path.parent.mkdir(parents=True, exist_ok=True)
        tmp = self.path.with_suffix(".tmp")
        tmp.write_text(f"{self.ceiling}\n")
        tmp.replace(self.path)


def write_summary(run_dir: Path, summary: dict[str, Any]) -> Path:
    path = run_dir / "summary.json"
    path.write_text(json.dumps(summary, indent=2, default=str))
    return path
