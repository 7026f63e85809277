"""The table and results.json of an experiment (`der plot`): per arm, the final success rate and the env
steps to 50% and 80% success over its seeds, and the ratio of env steps between arms (DER / no DER, or
each line value against the first) with a bootstrap interval. Pure: numpy and math.

A seed's success here is `smoothed_success`: over its last `smooth` iterations' episodes,
episode-weighted (default DEFAULT_SMOOTH = 3; smooth=1: each iteration's own rate). The curves in
results.json stay raw per-iteration values.
"""

from __future__ import annotations

import math
from typing import Any

import numpy as np

from der.results.load import (
    BOOTSTRAP_RESAMPLES,
    BOOTSTRAP_SEED,
    DEFAULT_LINES,
    DEFAULT_ROWS,
    DEFAULT_SMOOTH,
    DER_KEY,
    EPISODES,
    FIELDS,
    THRESHOLDS,
    ArmKey,
    Curve,
    Results,
    Run,
    arm_name,
    bootstrap_ratio,
    check_smooth,
    heading,
    label,
    mean_ci,
    rank_test,
    smoothed_success,
)


def final_success(run: Run, smooth: int = DEFAULT_SMOOTH) -> float:
    """The seed's smoothed success (over its last `smooth` iterations' episodes) at its last iteration,
    or where that window has no episodes at the last iteration whose window has some; NaN if none has."""
    values = smoothed_success(run, smooth)
    values = values[~np.isnan(values)]
    return float(values[-1]) if len(values) else math.nan


def steps_to(run: Run, threshold: float, smooth: int = DEFAULT_SMOOTH) -> float:
    """env_steps of the seed's first iteration whose smoothed success (over the last `smooth` iterations'
    episodes) is >= threshold; NaN if it never got there."""
    hit = np.flatnonzero(smoothed_success(run, smooth) >= threshold)
    return float(run.columns["env_steps"][hit[0]]) if len(hit) else math.nan


def _stat(values: np.ndarray) -> dict[str, float | int]:
    mean, half, n = mean_ci(values[:, None])
    return {"mean": float(mean[0]), "half_width": float(half[0]), "n": int(n[0])}


def arm_summary(seeds: list[Run], smooth: int = DEFAULT_SMOOTH) -> dict[str, Any]:
    """Final success rate over the seeds, and env steps to each threshold over the seeds that reached it
    (success over the last `smooth` iterations' episodes)."""
    finals = np.array([final_success(r, smooth) for r in seeds])
    out: dict[str, Any] = {"seeds": len(seeds), "final_success": _stat(finals)}
    for thr in THRESHOLDS:
        steps = np.array([steps_to(r, thr, smooth) for r in seeds])
        reached = steps[~np.isnan(steps)]
        out[f"steps_to_{thr:g}"] = {**_stat(reached), "reached": len(reached), "values": reached.tolist()}
    return out


def summary_table(results: Results, smooth: int = DEFAULT_SMOOTH) -> list[dict[str, Any]]:
    """One row per row value. DER vs no DER lines (the paper's): each arm's summary (None where the arm is
    absent) and the DER / no-DER ratio of mean env steps to each threshold with its bootstrap interval.
    Other lines: an entry per line value with its summary and the ratio to the first line value's (None
    for the first itself). Success: over each seed's last `smooth` iterations' episodes."""
    smooth = check_smooth(smooth)
    row_field, line_field = (FIELDS.get(k, k) for k in (results.rows_key, results.lines_key))
    lines = results.lines()
    table = []
    for value in results.rows():
        summaries = [arm_summary(s, smooth) if (s := results.arms.get((value, line))) else None
                     for line in lines]  # fmt: skip
        if results.paired:  # lines: [True, False]
            row: dict[str, Any] = {row_field: value, "der": summaries[0], "no_der": summaries[1]}
            row.update({f"ratio_{thr:g}": arm_ratio(summaries[0], summaries[1], thr) for thr in THRESHOLDS})
        else:
            entries = []
            for i, (line, summary) in enumerate(zip(lines, summaries, strict=True)):
                ratios = {
                    f"ratio_{t:g}": arm_ratio(summary, summaries[0], t) if i else None for t in THRESHOLDS
                }
                entries.append({line_field: line, "summary": summary, **ratios})
            row = {row_field: value, "lines": entries}
        table.append(row)
    return table


def _censored(arm: dict[str, Any] | None, key: str) -> np.ndarray:
    """An arm's per-seed env steps to a threshold, inf for each seed that did not reach it."""
    if arm is None:
        return np.array([])
    values = arm[key]["values"]
    return np.array([*values, *[math.inf] * (arm["seeds"] - len(values))], dtype=float)


def arm_ratio(num: dict[str, Any] | None, den: dict[str, Any] | None, threshold: float) -> dict[str, float]:
    """Arm `num`'s mean env steps to `threshold` over arm `den`'s (arm summaries), with its bootstrap
    interval (over the seeds that reached it), and the rank test of all their seeds (results.rank_test:
    `first`, the share of seed pairs where num's got there first, and its two-sided `p`)."""
    key = f"steps_to_{threshold:g}"
    ratio, low, high = bootstrap_ratio(*(np.array(arm[key]["values"] if arm else []) for arm in (num, den)))
    first, p = rank_test(_censored(num, key), _censored(den, key))
    return {"ratio": ratio, "low": low, "high": high, "first": first, "p": p}


def pm_cell(stat: dict[str, Any], fmt: str) -> str:
    if stat["n"] == 0:
        return "—"
    mean = format(stat["mean"], fmt)
    return mean if math.isnan(stat["half_width"]) else f"{mean} ± {format(stat['half_width'], fmt)}"


def _arm_cells(arm: dict[str, Any] | None) -> list[str]:
    if arm is None:
        return ["no runs"] * (1 + len(THRESHOLDS))
    cells = [f"{pm_cell(arm['final_success'], '.2f')} (n={arm['seeds']})"]
    for thr in THRESHOLDS:
        st = arm[f"steps_to_{thr:g}"]
        cells.append(f"{pm_cell(st, ',.0f')} ({st['reached']}/{arm['seeds']} reached)")
    return cells


def ratio_cell(r: dict[str, float]) -> str:
    ratio = "—" if math.isnan(r["ratio"]) else f"{r['ratio']:.2f} [{r['low']:.2f}, {r['high']:.2f}]"
    return ratio if math.isnan(r["p"]) else f"{ratio}; first {r['first']:.2f}, p={r['p']:.2f}"


def _table_columns(rows: list[dict[str, Any]], lines_key: str) -> tuple[list[str], list[str], list[Any]]:
    """Either shape of `summary_table` as one: the line names, the ratio names, and per row its arms'
    summaries and the dicts that hold its ratios (`ratio_<threshold>`), in column order."""
    if lines_key == DER_KEY:
        return ["DER", "no DER"], ["DER / no DER"], [([r["der"], r["no_der"]], [r]) for r in rows]
    field = FIELDS.get(lines_key, lines_key)
    names = [label(lines_key, e[field]) for e in rows[0]["lines"]] if rows else []
    body = [([e["summary"] for e in r["lines"]], r["lines"][1:]) for r in rows]
    return names, [f"{name} / {names[0]}" for name in names[1:]], body


def success_window(smooth: int) -> str:
    """The footnote's words for the table's success window."""
    if smooth == 1:
        return "success over the last 1 iteration's episodes (each iteration's own success rate, --smooth 1)"
    return f"success over the last {smooth} iterations' episodes, episode-weighted (--smooth {smooth})"


def markdown_table(rows: list[dict[str, Any]], rows_key: str = DEFAULT_ROWS, lines_key: str = DEFAULT_LINES,
                   smooth: int = DEFAULT_SMOOTH) -> str:  # fmt: skip
    """The table of `summary_table` (made with the same `smooth`) in markdown, with a line on what each
    column means."""
    smooth = check_smooth(smooth)
    row_field = FIELDS.get(rows_key, rows_key)
    names, ratio_names, body = _table_columns(rows, lines_key)
    head = [row_field, *(f"final success, {name}" for name in names)]
    for thr in THRESHOLDS:
        pct = f"{thr:.0%}"
        head += [*(f"env steps to {pct}, {name}" for name in names), *(f"{r} to {pct}" for r in ratio_names)]
    lines = ["| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
    for row, (summaries, ratio_dicts) in zip(rows, body, strict=True):
        arm_cells = [_arm_cells(arm) for arm in summaries]
        cells = [heading(rows_key, row[row_field], "`"), *(c[0] for c in arm_cells)]
        for i, thr in enumerate(THRESHOLDS, 1):
            cells += [*(c[i] for c in arm_cells), *(ratio_cell(r[f"ratio_{thr:g}"]) for r in ratio_dicts)]
        lines.append("| " + " | ".join(cells) + " |")
    if lines_key == DER_KEY:
        versus = "DER / no DER: the ratio of those mean env steps"
        faster = "DER reached it in fewer env steps"
    else:
        first = names[0] if names else "the first line"
        versus = f"X / {first}: the ratio of line X's mean env steps to those of {first},"
        faster = f"X reached it in fewer env steps than {first}"
    lines += [
        "",
        "Mean ± 95% Student-t half-width over seeds. A seed's success at an iteration: "
        f"{success_window(smooth)}; its first iterations take those there are so far. Final success: a "
        "seed's success at its last iteration (with episodes in its window). Env steps to X%: the env "
        "steps of a seed's first iteration with success >= X, over the seeds that reached it (k/n "
        "reached). The curves in the figures are raw per-iteration values; a seed that stopped at its "
        "success target keeps its last value to the end of its arm's curve, the furthest any seed of the arm "
        "got to (it is done, not missing). "
        f"{versus} with a 95% "
        "percentile bootstrap interval "
        f"({BOOTSTRAP_RESAMPLES} resamples of each arm's reaching seeds, seed {BOOTSTRAP_SEED}); below 1: "
        f"{faster}; — where either arm has fewer than 2 seeds that reached it. First, p: a rank test "
        "of all the seeds (Mann-Whitney), a seed that never got there counting as slower than any that did: "
        "first is the share of seed pairs in which the first-named arm got there in fewer env steps (ties "
        "half), p its two-sided exact permutation p-value (with 3 seeds an arm the smallest p there is, "
        "every seed of one arm before every seed of the other, is 0.10).",
    ]
    return "\n".join(lines)


# ---- results.json ----------------------------------------------------------------------------------
def _json_floats(values: Any) -> Any:
    """NaN as null, so results.json is standard JSON."""
    if isinstance(values, dict):
        return {k: _json_floats(v) for k, v in values.items()}
    if isinstance(values, (list, tuple, np.ndarray)):
        return [_json_floats(v) for v in values]
    if isinstance(values, (float, np.floating)):
        return None if math.isnan(values) else float(values)
    if isinstance(values, np.integer):
        return int(values)
    return values


def _run_entry(run: Run) -> dict[str, Any]:
    return {"name": run.name, "seed": run.seed, "run_dir": str(run.run_dir)}


def _curve_entry(c: Curve) -> dict[str, Any]:
    return {"x": c.x, "mean": c.mean, "half_width": c.half_width, "n": c.n}


def equal_weight_runs(results: Results) -> list[str]:
    """The runs whose progress.csv has no episodes_this_iter (older runs): their iterations weigh the
    same in the table's success window."""
    return [r.name for seeds in results.arms.values() for r in seeds if EPISODES not in r.columns]


def results_document(results: Results, curves_by_x: dict[str, dict[ArmKey, dict[str, Curve]]],
                     table: list[dict[str, Any]], command: str, smooth: int = DEFAULT_SMOOTH,
                     runs: list[dict[str, Any]] | None = None,
                     factors: list[dict[str, Any]] | None = None) -> dict[str, Any]:  # fmt: skip
    """What results.json holds: the arms (their row and line values) and their seeds, every plotted
    array (raw per-iteration values), the table and its success window (`smooth` iterations, and the runs
    weighing their iterations equally in it), the per-run table (der/results/runs.py), the command;
    `factors` (der/results/factors.py, der plot --one-factor) where given."""
    keys = (results.rows_key, results.lines_key)
    row_field, line_field = (FIELDS.get(k, k) for k in keys)
    arms = {
        arm_name(k, *keys): {row_field: k[0], line_field: k[1], "runs": [_run_entry(r) for r in seeds]}
        for k, seeds in results.arms.items()
    }
    plotted = {
        x: {
            arm_name(k, *keys): {m: _curve_entry(c) for m, c in by_metric.items()}
            for k, by_metric in by_arm.items()
        }
        for x, by_arm in curves_by_x.items()
    }
    doc = {
        "command": command,
        "env_id": results.env_id,
        "arms": arms,
        "skipped": [{"name": n, "reason": why} for n, why in results.skipped],
        "curves": plotted,
        "smooth": smooth,
        "equal_weight_runs": equal_weight_runs(results),
        "table": table,
        "runs": runs or [],
    }
    if factors is not None:
        doc["factors"] = factors
    return _json_floats(doc)
