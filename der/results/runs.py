"""The per-run table of an experiment (`der plot`'s "Runs" section and results.json's `runs`): what each
seed did, to read why two arms differ where their means do not say. DER can only act once a run has had
a successful episode (the pool is empty before), so the table gives the env steps of each seed's first
success, the pool's episodes at the end and the demo zones' transitions from the pool and from human
demos, when the zones had lost the last of their human demos, and how much of training the demos made
up (their share of the transitions the shards sampled), next to how the run stopped and its final
success. Pure: numpy and math.
"""

from __future__ import annotations

import math
from typing import Any

import numpy as np

from der.results.load import DEFAULT_SMOOTH, Results, Run, arm_name, check_smooth
from der.results.table import final_success, success_window


def first_success_steps(run: Run) -> float:
    """env_steps of the seed's first iteration with a successful episode (success rate > 0); NaN if none."""
    hit = np.flatnonzero(run.columns["success_rate"] > 0)  # NaN (no episodes) compares False
    return float(run.columns["env_steps"][hit[0]]) if len(hit) else math.nan


def human_demos_gone_steps(run: Run) -> float:
    """env_steps of the seed's first iteration whose demo zones held no human-demo transitions after an
    iteration that held some (DER on: the pool's episodes took their place); NaN if that never happened
    or progress.csv has no such column."""
    human = run.columns.get("zone_human_total")
    if human is None:
        return math.nan
    had = np.maximum.accumulate(np.nan_to_num(human, nan=0.0) > 0)  # some human demos held so far
    gone = np.flatnonzero(had & (human == 0))
    return float(run.columns["env_steps"][gone[0]]) if len(gone) else math.nan


def last_value(run: Run, column: str) -> float:
    """The column's value at the seed's last iteration that has one; NaN where progress.csv has no such
    column (older runs) or no value."""
    values = run.columns.get(column)
    if values is None:
        return math.nan
    values = values[~np.isnan(values)]
    return float(values[-1]) if len(values) else math.nan


def mean_share(run: Run, column: str, where: str | None = None) -> float:
    """The mean over iterations of a per-iteration share column (iterations with a value; with `where`,
    only those whose `where` column is > 0); NaN where progress.csv has no such column or no value."""
    values = run.columns.get(column)
    if values is None:
        return math.nan
    keep = ~np.isnan(values)
    if where is not None:
        cond = run.columns.get(where)
        keep &= (cond > 0) if cond is not None else False
    return float(values[keep].mean()) if keep.any() else math.nan


def run_row(run: Run, smooth: int = DEFAULT_SMOOTH) -> dict[str, Any]:
    return {
        "name": run.name,
        "seed": run.seed,
        "stop": run.stop,
        "iterations": len(run.columns["iteration"]),
        "env_steps": float(run.columns["env_steps"][-1]),
        "first_success_env_steps": first_success_steps(run),
        "final_success": final_success(run, smooth),
        "pool_episodes": last_value(run, "pool_episodes"),
        "zone_pool_transitions": last_value(run, "zone_pool_total"),
        "zone_human_transitions": last_value(run, "zone_human_total"),
        "human_demos_gone_env_steps": human_demos_gone_steps(run),
        "sampled_human_share": mean_share(run, "sampled_human_share"),
        "sampled_pool_share": mean_share(run, "sampled_pool_share", where="zone_pool_total"),
    }


def runs_table(results: Results, smooth: int = DEFAULT_SMOOTH) -> list[dict[str, Any]]:
    """One entry per run, arm by arm in the table's order, seeds in order: its arm's name and `run_row`."""
    smooth = check_smooth(smooth)
    keys = (results.rows_key, results.lines_key)
    return [
        {"arm": arm_name(key, *keys), **run_row(run, smooth)}
        for key, seeds in results.arms.items()
        for run in seeds
    ]


def _count(value: float) -> str:
    return "—" if math.isnan(value) else f"{value:,.0f}"


def _share(value: float) -> str:
    return "—" if math.isnan(value) else f"{value:.1%}"


def _cell(text: str) -> str:
    return text.replace("|", "\\|")


def runs_markdown(rows: list[dict[str, Any]], smooth: int = DEFAULT_SMOOTH) -> str:
    """`runs_table` as a markdown table, with a line on what each column means."""
    head = ["arm", "seed", "stopped by", "env steps", "first success at", "final success", "pool episodes",
            "zone transitions from the pool", "from human demos", "human demos gone at",
            "samples from human demos", "samples from pool demos"]  # fmt: skip
    lines = ["| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
    for r in rows:
        final = "—" if math.isnan(r["final_success"]) else f"{r['final_success']:.2f}"
        stop = _cell(r["stop"]) if r["stop"] is not None else "(running: no summary.json)"
        cells = [_cell(r["arm"]), str(r["seed"]), stop, _count(r["env_steps"]),
                 _count(r["first_success_env_steps"]), final, _count(r["pool_episodes"]),
                 _count(r["zone_pool_transitions"]), _count(r["zone_human_transitions"]),
                 _count(r["human_demos_gone_env_steps"]), _share(r["sampled_human_share"]),
                 _share(r["sampled_pool_share"])]  # fmt: skip
        lines.append("| " + " | ".join(cells) + " |")
    lines += [
        "",
        "Env steps: at the run's last iteration. First success at: the env steps of its first iteration "
        f"with a successful episode (before it the pool is empty and DER has nothing to add). Final "
        f"success: {success_window(smooth)}, at the last iteration. Pool episodes and the demo zones' "
        "transitions (all shards): at the last iteration. Human demos gone at: the env steps of the first "
        "iteration whose zones held none of the human demos they had held (DER on: pool episodes took "
        "their place). Samples from human / pool demos: their share of "
        "the transitions the shards handed out in samples, the mean of the iterations' shares (for pool "
        "demos, over the iterations whose zones held pool transitions); — where progress.csv has no such "
        "column (runs of older builds) or no iteration qualifies.",
    ]
    return "\n".join(lines)
