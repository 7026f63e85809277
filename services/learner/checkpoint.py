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
from shared.service.persist import fsync_dir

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


def _why(e: Exception) -> str:
    """An exception in one short line (torch's load errors run to several long sentences)."""
    text = (str(e).strip().splitlines() or [""])[0]
    return f"{type(e).__name__}: {text[:200]}{'...' if len(text) > 200 else ''}"


def load_resume_state(run_dir: Path) -> tuple[Path | None, dict[str, Any] | None, list[str]]:
    """(path, state, refused) of the checkpoint to resume from; (None, None, refused) when the run has
    none that loads.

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
                refused.append(f"{path.name}: {_why(e)}")
    if not loaded:
        for path in sorted(ckpt_dir.glob("iter_*.pt"), reverse=True):
            try:
                loaded.append((path, torch.load(path, map_location="cpu", weights_only=True)))
                break
            except Exception as e:
                refused.append(f"{path.name}: {_why(e)}")
    for r in refused:
        log.warning("refused learner checkpoint %s", r)
    if not loaded:
        return None, None, refused
    path, state = max(loaded, key=lambda x: _progress(x[1]))
    return path, state, refused


def nothing_to_resume(run_dir: Path, refused: list[str]) -> str:
    """What --resume found when no learner checkpoint of `run_dir` loads, in one line."""
    ckpt_dir = run_dir / "checkpoints"
    if refused:
        found = "; ".join(refused)
    elif not ckpt_dir.is_dir():
        found = f"{ckpt_dir} does not exist"
    else:
        names = sorted(p.name for p in ckpt_dir.iterdir())
        found = f"no latest.pt, final.pt or iter_*.pt in {ckpt_dir}" + (
            f" (only {', '.join(names)})" if names else ""
        )
    return f"--resume: no learner checkpoint to resume from: {found}"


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
        with open(tmp, "w") as f:  # on disk before any version under the new ceiling goes out
            f.write(f"{self.ceiling}\n")
            f.flush()
            os.fsync(f.fileno())
        tmp.replace(self.path)
        fsync_dir(self.path.parent)


def write_summary(run_dir: Path, summary: dict[str, Any]) -> Path:
    path = run_dir / "summary.json"
    path.write_text(json.dumps(summary, indent=2, default=str))
    return path
