"""TensorBoard scalars of a run (`tensorboard --logdir runs/`): every numeric progress.csv column of an
iteration, and each shard's inserts and zone by source, at the iteration's env-step count.

Tags: `progress/<column>` (success rate, reward, losses, rates, ...), `shard<k>/<column>` for the
per-shard columns, and `shard<k>/inserted_<source>`, `shard<k>/zone_<source>`, `shard<k>/refreshes` from
the shards' latest stats. Written under RUN_DIR/tensorboard/ and flushed every iteration, so a live run
can be watched; a resumed run appends a new event file there and its steps go on.
"""

from __future__ import annotations

import math
import re
from pathlib import Path
from typing import Any

SHARD_COLUMN = re.compile(r"^shard(\d+)_(.+)$")


def scalars(row: dict[str, Any], shard_stats: dict[int, dict[str, Any]]) -> dict[str, float]:
    """The tag -> value pairs of one iteration (pure): numbers only, empty and non-finite cells left out."""
    out: dict[str, float] = {}
    for col, value in row.items():
        if isinstance(value, bool) or not isinstance(value, (int, float)) or not math.isfinite(value):
            continue
        m = SHARD_COLUMN.match(col)
        out[f"shard{m.group(1)}/{m.group(2)}" if m else f"progress/{col}"] = float(value)
    if "progress/q_bound" in out:  # the band's lower edge, for the critic chart
        out["progress/q_bound_low"] = -out["progress/q_bound"]
    for k, st in sorted(shard_stats.items()):
        shard = st.get("shard", {})
        for source, n in shard.get("inserted", {}).items():
            out[f"shard{k}/inserted_{source}"] = float(n)
        for source, n in shard.get("zone_by_source", {}).items():
            out[f"shard{k}/zone_{source}"] = float(n)
        if "refreshes" in shard:
            out[f"shard{k}/refreshes"] = float(shard["refreshes"])
    return out


class ScalarLog:
    """A SummaryWriter opened at the first write (tensorboard is imported only then)."""

    def __init__(self, log_dir: Path, enabled: bool = True) -> None:
        self.log_dir, self.enabled = log_dir, enabled
        self._writer: Any = None

    def write(self, row: dict[str, Any], shard_stats: dict[int, dict[str, Any]]) -> None:
        if not self.enabled:
            return
        if self._writer is None:
            from torch.utils.tensorboard import SummaryWriter

            self._writer = SummaryWriter(log_dir=str(self.log_dir))
            # One chart of the critic's mean Q against the range the rewards allow
            # (services/learner/q_range.py): a diverging critic is the line leaving the band (issue 33).
            self._writer.add_custom_scalars({"critic": {"mean Q and the range the rewards allow": [
                "Margin", ["progress/mean_q", "progress/q_bound_low", "progress/q_bound"]]}})  # fmt: skip
        step = int(row["env_steps"])
        for tag, value in scalars(row, shard_stats).items():
            self._writer.add_scalar(tag, value, global_step=step)
        self._writer.flush()

    def close(self) -> None:
        if self._writer is not None:
            self._writer.close()
            self._writer = None
