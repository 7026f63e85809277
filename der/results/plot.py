"""The figure of an experiment (`der plot`), as the paper's Fig. 3/4: one row per row value, success
rate left and mean episode reward right, each line value as its seeds' mean over a shaded 95% band.
matplotlib is imported inside `plot_figure` (Agg canvas), so the rest of der never loads it.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

from der.results.load import (
    LINE_COLORS,
    METRIC_LABELS,
    METRICS,
    X_LABELS,
    ArmKey,
    Curve,
    Results,
    Value,
    heading,
    label,
)


def _panel(ax: Any, row: Value, metric: str, arm_curves: dict[ArmKey, dict[str, Curve]], x_key: str,
           styles: list[tuple[Value, str, str]]) -> tuple[list[Any], list[str]]:  # fmt: skip
    """One panel: each arm's mean line over its shaded 95% band."""
    handles, labels = [], []
    for line_value, name, color in styles:
        if (row, line_value) not in arm_curves:
            continue
        c = arm_curves[(row, line_value)][metric]
        (line,) = ax.plot(c.x, c.mean, color=color, lw=1.6)
        band = ax.fill_between(c.x, c.mean - c.half_width, c.mean + c.half_width, color=color, alpha=0.22,
                               lw=0)  # fmt: skip
        handles.append((line, band))
        labels.append(f"{name}: mean, 95% CI")
    ax.set_xlabel(X_LABELS[x_key])
    ax.set_ylabel(METRIC_LABELS[metric])
    ax.grid(alpha=0.3)
    if metric == "success_rate":
        ax.set_ylim(-0.03, 1.03)
    return handles, labels


def save_figure(fig: Any, out_base: Path) -> list[Path]:
    """`out_base`.png (120 dpi) and .svg of a matplotlib figure; the SVG the same for the same data."""
    from matplotlib import rc_context

    out_base.parent.mkdir(parents=True, exist_ok=True)
    paths = [out_base.with_suffix(".png"), out_base.with_suffix(".svg")]
    with rc_context({"svg.hashsalt": "der-plot"}):
        fig.savefig(paths[0], dpi=120)
        fig.savefig(paths[1], metadata={"Date": None})
    return paths


def plot_figure(results: Results, arm_curves: dict[ArmKey, dict[str, Curve]], x_key: str,
                out_base: Path) -> list[Path]:  # fmt: skip
    """`out_base`.png and .svg: one row per row value (by default per structure), success rate left and
    mean episode reward right, each line value (DER and no DER) as the seeds' mean with a shaded 95%
    band (none where one seed contributes)."""
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    values = results.rows()
    styles = [(v, label(results.lines_key, v), LINE_COLORS[i % len(LINE_COLORS)])
              for i, v in enumerate(results.lines())]  # fmt: skip
    fig = Figure(figsize=(11, 3.2 * len(values) + 0.6), layout="constrained")
    FigureCanvasAgg(fig)
    fig.suptitle(f"{results.env_id}: mean over seeds with a 95% band (Student t)")
    rows = fig.subfigures(len(values), 1, squeeze=False)[:, 0]
    for subfig, row in zip(rows, values, strict=True):
        counts = ", ".join(f"{name} {len(results.arms.get((row, v), []))} seeds" for v, name, _ in styles)
        subfig.suptitle(f"{heading(results.rows_key, row)}: {counts}")
        axes = subfig.subplots(1, len(METRICS))
        for ax, metric in zip(axes, METRICS, strict=True):
            handles, labels = _panel(ax, row, metric, arm_curves, x_key, styles)
        axes[0].legend(handles, labels, loc="best", fontsize="small")
    return save_figure(fig, out_base)
