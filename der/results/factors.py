"""A one-factor-at-a-time study (`der plot --one-factor`): a grid that varies each of its two keys (the
--rows and --lines keys) around a default setting while the other stays at its default, e.g.
peg-in-hole-study: refresh intervals 250 / 1,000 / 4,000 at 2 shards, and 1 / 2 / 4 shards at 1,000.

Each key's default is the value most of the runs have (in such a grid the default setting is in every
block). For each key, its values at the other key's default are compared with the default: final
success, env steps to 50% and 80% (as the main table computes them, success over each seed's last
`smooth` iterations' episodes) and the ratio of mean env steps to the default's with a bootstrap
interval. The figure draws that per key: a column per key, a row per measure, each seed a dot and the
seeds' mean with its 95% Student-t interval.

Pure apart from `plot_factors`, which imports matplotlib (Agg canvas) when called.
"""

from __future__ import annotations

import math
from collections import Counter
from pathlib import Path
from typing import Any

import numpy as np

from der.results.load import THRESHOLDS, Results, ResultsError, Value, label, mean_ci, ordered, value_text
from der.results.table import arm_ratio, arm_summary, final_success, pm_cell, ratio_cell, success_window


def factor_defaults(results: Results) -> dict[str, Value]:
    """Each key's default: the value with the most runs; ResultsError naming the values on a tie."""
    out: dict[str, Value] = {}
    for i, key in enumerate((results.rows_key, results.lines_key)):
        counts = Counter({v: 0 for v in {arm[i] for arm in results.arms}})
        for arm, seeds in results.arms.items():
            counts[arm[i]] += len(seeds)
        top = counts.most_common()
        if len(top) > 1 and top[0][1] == top[1][1]:
            tied = [value_text(v) for v in ordered(key, {v for v, n in top if n == top[0][1]})]
            raise ResultsError(
                f"--one-factor: cannot tell the default of {key}: {', '.join(tied)} have {top[0][1]} runs "
                "each (the default setting is the one most runs share)"
            )
        out[key] = top[0][0]
    return out


def factor_table(results: Results, smooth: int) -> list[dict[str, Any]]:
    """Per key: `key`, `default`, `at` (the other key at its default) and `values`: each value of the key
    that has runs at the other's default, in order, with its arm summary, its seeds' final success and
    the ratios of its mean env steps to the default's (None for the default itself)."""
    defaults = factor_defaults(results)
    keys = (results.rows_key, results.lines_key)
    center = (defaults[keys[0]], defaults[keys[1]])
    if center not in results.arms:
        raise ResultsError(f"--one-factor: no runs at the default setting {label(keys[0], center[0])}, "
                           f"{label(keys[1], center[1])}")  # fmt: skip
    base = arm_summary(results.arms[center], smooth)
    table = []
    for i, key in enumerate(keys):
        other = keys[1 - i]

        def arm_of(value: Value, _i: int = i) -> tuple[Value, Value]:
            return (value, center[1]) if _i == 0 else (center[0], value)

        present = {arm[i] for arm in results.arms if arm[1 - i] == center[1 - i]}
        values = []
        for value in ordered(key, present):
            seeds = results.arms[arm_of(value)]
            summary = arm_summary(seeds, smooth)
            is_default = value == defaults[key]
            ratios = {f"ratio_{t:g}": None if is_default else arm_ratio(summary, base, t) for t in THRESHOLDS}
            finals = [final_success(r, smooth) for r in seeds]
            values.append({"value": value, "default": is_default, "summary": summary,
                           "final_values": finals, **ratios})  # fmt: skip
        table.append({"key": key, "default": defaults[key], "at": {other: defaults[other]}, "values": values})
    return table


def factor_markdown(table: list[dict[str, Any]], smooth: int) -> str:
    """A markdown table per key of `factor_table`, and what the columns mean."""
    parts = []
    for factor in table:
        key, (other, at) = factor["key"], next(iter(factor["at"].items()))
        head = [f"{key} ({label(other, at)})", "final success",
                *(f"env steps to {t:.0%}" for t in THRESHOLDS),
                *(f"X / default to {t:.0%}" for t in THRESHOLDS)]  # fmt: skip
        rows = ["| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
        for entry in factor["values"]:
            s = entry["summary"]
            name = value_text(entry["value"]) + (" (default)" if entry["default"] else "")
            cells = [name, f"{pm_cell(s['final_success'], '.2f')} (n={s['seeds']})"]
            for t in THRESHOLDS:
                st = s[f"steps_to_{t:g}"]
                cells.append(f"{pm_cell(st, ',.0f')} ({st['reached']}/{s['seeds']} reached)")
            cells += [
                "reference" if entry["default"] else ratio_cell(entry[f"ratio_{t:g}"]) for t in THRESHOLDS
            ]
            rows.append("| " + " | ".join(cells) + " |")
        parts.append("\n".join(rows))
    note = (
        "One key varied at a time, the other at its default (the value most runs have). Mean ± 95% "
        f"Student-t half-width over seeds; success: {success_window(smooth)}. X / default: the ratio of "
        "X's mean env steps to the default's, with a 95% percentile bootstrap interval (below 1: X got "
        "there in fewer env steps); — where either has fewer than 2 seeds that reached it. First, p: "
        "the rank test of the table of every setting below, X against the default."
    )
    return "\n\n".join([*parts, note])


MEASURES = (("steps_to_0.5", "env steps to 50% success"), ("steps_to_0.8", "env steps to 80% success"),
            ("final", "final success rate"))  # fmt: skip


# The env-steps panels end this far above their highest seed: a t interval of 2-3 seeds can run to
# several times the budget, and an axis drawn to its end would squash every seed's dot to the bottom.
STEPS_HEADROOM = 1.25


def steps_axis_top(points: list[np.ndarray]) -> float | None:
    """The top of an env-steps panel whose values' seeds are `points`: STEPS_HEADROOM x the highest seed
    (None where no seed got there: matplotlib's own limits)."""
    highest = max((float(ys.max()) for ys in points if len(ys)), default=None)
    return None if highest is None or highest <= 0 else STEPS_HEADROOM * highest


def _points(entry: dict[str, Any], measure: str) -> np.ndarray:
    if measure == "final":
        return np.array([v for v in entry["final_values"] if not math.isnan(v)], dtype=float)
    return np.array(entry["summary"][measure]["values"], dtype=float)


def plot_factors(results: Results, table: list[dict[str, Any]], out_base: Path) -> list[Path]:
    """`out_base`.png and .svg: a column per key, a row per measure (env steps to 50% and to 80%, final
    success); at each of the key's values its seeds as dots (those that reached it, k/n written above)
    and their mean with its 95% t interval. An env-steps panel ends at `steps_axis_top`; an interval cut
    there has its upper end written at the top ("↑ 614,000")."""
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    from der.results.plot import save_figure

    fig = Figure(figsize=(5.2 * len(table), 9.0), layout="constrained")
    FigureCanvasAgg(fig)
    fig.suptitle(f"{results.env_id}: one key at a time (seeds as dots; mean with 95% t interval)")
    axes = fig.subplots(len(MEASURES), len(table), squeeze=False)
    rng = np.random.default_rng(0)  # the dots' horizontal jitter, the same every time
    for col, factor in enumerate(table):
        entries = factor["values"]
        other, at = next(iter(factor["at"].items()))
        for row, (measure, ylabel) in enumerate(MEASURES):
            ax = axes[row][col]
            points = [_points(entry, measure) for entry in entries]
            top = None if measure == "final" else steps_axis_top(points)
            for x, (entry, ys) in enumerate(zip(entries, points, strict=True)):
                seeds = entry["summary"]["seeds"]
                ax.scatter(x + rng.uniform(-0.12, 0.12, len(ys)), ys, s=18, color="tab:gray", alpha=0.8,
                           zorder=2)  # fmt: skip
                if len(ys):
                    mean, half, _ = mean_ci(ys[:, None])
                    err = None if math.isnan(half[0]) else half[0]
                    ax.errorbar([x], mean, yerr=err, fmt="o", color="tab:blue", capsize=5, ms=7, zorder=3)
                    if top is not None and err is not None and mean[0] + err > top:
                        ax.annotate(f"↑ {mean[0] + err:,.0f}", (x, 0.98), xycoords=("data", "axes fraction"),
                                    xytext=(6, 0), textcoords="offset points", ha="left", va="top",
                                    fontsize="small", color="tab:blue")  # fmt: skip
                if measure != "final":
                    ax.annotate(f"{len(ys)}/{seeds}", (x, 1.0), xycoords=("data", "axes fraction"),
                                ha="center", va="bottom", fontsize="small")  # fmt: skip
            names = [value_text(e["value"]) + (" (default)" if e["default"] else "") for e in entries]
            ax.set_xticks(range(len(entries)), names)
            ax.set_xlim(-0.6, len(entries) - 0.4)
            ax.set_ylabel(ylabel)
            ax.grid(alpha=0.3, axis="y")
            if measure == "final":
                ax.set_ylim(-0.03, 1.03)
                ax.set_xlabel(f"{factor['key']} ({label(other, at)})")
            else:  # a t interval of 2-3 seeds can reach below 0 env steps: cut at 0
                ax.set_ylim(bottom=0, top=top)
    return save_figure(fig, out_base)
