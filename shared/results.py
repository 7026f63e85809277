"""Results of an experiment (`der plot`): run directories read, seeds averaged per arm, the table and the
figures of the paper's Fig. 3/4 (success rate left, mean episode reward right, one row per replay
structure, DER vs no DER, mean of the seeds with a 95% Student-t band).

Pure: numpy, csv, json and yaml; matplotlib only inside `plot_figure`, imported there (Agg canvas).

An arm is (replay.structure, der.enabled); its seeds are its runs. A seed's value at x is the value of
its last iteration with x-column <= x (a step function, no interpolation), NaN before its first row and
past its last one, so each point averages only the seeds that reached it; rows whose value is empty
(an iteration without episodes) are skipped, so the seed keeps its previous value there.
"""

from __future__ import annotations

import csv
import json
import math
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import yaml

INDEX = "index.json"
X_AXES = ("env_steps", "iteration")
METRICS = ("success_rate", "episode_reward_mean")
COLUMNS = ("iteration", "env_steps", *METRICS)
THRESHOLDS = (0.5, 0.8)
BOOTSTRAP_RESAMPLES = 2000
BOOTSTRAP_SEED = 0
# The paper's names of the replay structures (Sec. 4), in its order; unknown structures follow, sorted.
STRUCTURE_NAMES = {
    "none": "No Human Demos",
    "one_shot_all": "One Shot in All Buffers",
    "all_shots_all": "All Shots in All Buffers",
    "one_shot_each": "Each Buffer Taking One Shot",
}
METRIC_LABELS = {"success_rate": "success rate", "episode_reward_mean": "mean episode reward"}
X_LABELS = {"env_steps": "env steps", "iteration": "iteration"}
# 0.975 quantiles of Student's t by degrees of freedom (1..30), so no scipy is needed for n <= 31 seeds.
T_975 = (
    12.706204736, 4.302652730, 3.182446305, 2.776445105, 2.570581836, 2.446911851, 2.364624252,
    2.306004135, 2.262157163, 2.228138852, 2.200985160, 2.178812830, 2.160368656, 2.144786688,
    2.131449546, 2.119905299, 2.109815578, 2.100922040, 2.093024054, 2.085963447, 2.079613845,
    2.073873068, 2.068657610, 2.063898562, 2.059538553, 2.055529439, 2.051830516, 2.048407142,
    2.045229642, 2.042272456,
)  # fmt: skip
Z_975 = 1.959963984540054

ArmKey = tuple[str, bool]  # (replay.structure, der.enabled)


class ResultsError(ValueError):
    """A results directory that cannot be plotted; the message names the file and the problem."""


@dataclass(frozen=True)
class Run:
    """One seed of one arm: its config's keys and its progress.csv columns (rows in iteration order)."""

    name: str
    run_dir: Path
    structure: str
    der: bool
    seed: int
    env_id: str
    columns: dict[str, np.ndarray]  # COLUMNS -> float arrays of equal length; NaN where empty

    @property
    def arm(self) -> ArmKey:
        return (self.structure, self.der)


@dataclass(frozen=True)
class Results:
    """A results directory's runs grouped into arms (one env id), and the runs skipped with the reason."""

    results_dir: Path
    env_id: str
    arms: dict[ArmKey, list[Run]]
    skipped: list[tuple[str, str]] = field(default_factory=list)

    def structures(self) -> list[str]:
        present = {s for s, _ in self.arms}
        known = [s for s in STRUCTURE_NAMES if s in present]
        return known + sorted(present - set(known))


@dataclass(frozen=True)
class Curve:
    """One arm's metric on a grid: the seeds' mean, the 95% half-width and the seeds contributing."""

    x: np.ndarray
    mean: np.ndarray
    half_width: np.ndarray
    n: np.ndarray


# ---- statistics ------------------------------------------------------------------------------------
def t_quantile(dof: int) -> float:
    """The 0.975 quantile of Student's t with `dof` degrees of freedom (two-sided 95%): the table up to 30,
    scipy beyond when installed, else the Cornish-Fisher expansion around the normal (error < 1e-4)."""
    if dof < 1:
        raise ValueError(f"t_quantile: dof must be >= 1, got {dof}")
    if dof <= len(T_975):
        return T_975[dof - 1]
    try:
        from scipy.stats import t as student_t
    except ImportError:
        z = Z_975
        return z + (z**3 + z) / (4 * dof) + (5 * z**5 + 16 * z**3 + 3 * z) / (96 * dof**2)
    return float(student_t.ppf(0.975, dof))


def mean_ci(values: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Column-wise mean, 95% Student-t half-width and count of a (seeds, points) array, NaN skipped;
    the mean is NaN where no seed has a value, the half-width where fewer than two have."""
    values = np.atleast_2d(np.asarray(values, dtype=float))
    ok = ~np.isnan(values)
    n = ok.sum(axis=0)
    total = np.where(ok, values, 0.0).sum(axis=0)
    mean = np.divide(total, n, out=np.full(n.shape, np.nan), where=n > 0)
    sq = np.where(ok, (values - mean) ** 2, 0.0).sum(axis=0)
    var = np.divide(sq, n - 1, out=np.full(n.shape, np.nan), where=n > 1)
    t = np.array([t_quantile(int(k) - 1) if k > 1 else np.nan for k in n])
    half = t * np.sqrt(var) / np.sqrt(np.maximum(n, 1))
    return mean, half, n


def bootstrap_ratio(num: np.ndarray, den: np.ndarray, resamples: int = BOOTSTRAP_RESAMPLES,
                    seed: int = BOOTSTRAP_SEED) -> tuple[float, float, float]:  # fmt: skip
    """mean(num) / mean(den) and its 95% percentile-bootstrap interval, each sample resampled with
    replacement on its own; all NaN when either has fewer than two values. Deterministic (fixed seed)."""
    num, den = np.asarray(num, dtype=float), np.asarray(den, dtype=float)
    if len(num) < 2 or len(den) < 2:
        return math.nan, math.nan, math.nan
    rng = np.random.default_rng(seed)
    num_means = rng.choice(num, size=(resamples, len(num)), replace=True).mean(axis=1)
    den_means = rng.choice(den, size=(resamples, len(den)), replace=True).mean(axis=1)
    low, high = np.percentile(num_means / den_means, [2.5, 97.5])
    return float(num.mean() / den.mean()), float(low), float(high)


# ---- reading ---------------------------------------------------------------------------------------
def read_progress(path: Path) -> dict[str, np.ndarray]:
    """progress.csv's COLUMNS as float arrays sorted by iteration; empty metric cells become NaN."""
    try:
        with open(path, newline="") as f:
            reader = csv.DictReader(f)
            missing = [c for c in COLUMNS if c not in (reader.fieldnames or COLUMNS)]
            if missing:
                raise ResultsError(f"{path}: no column {', '.join(missing)} (columns: {reader.fieldnames})")
            raw = list(reader)
    except (OSError, csv.Error, UnicodeDecodeError) as e:
        raise ResultsError(f"{path}: not a readable CSV ({e})") from None
    if raw and None in raw[-1].values():  # a running learner's row half written: read it next time
        raw.pop()
    rows = [[_cell(path, line, row, c) for c in COLUMNS] for line, row in enumerate(raw, 2)]
    data = np.array(rows, dtype=float).reshape(len(rows), len(COLUMNS))
    data = data[np.argsort(data[:, 0], kind="stable")]
    return {c: data[:, i] for i, c in enumerate(COLUMNS)}


def _cell(path: Path, line: int, row: dict[str, Any], column: str) -> float:
    text = (row.get(column) or "").strip()
    if not text and column in METRICS:
        return math.nan
    try:
        return float(text)
    except ValueError:
        raise ResultsError(f"{path}: line {line}: {column} {text!r} is not a number") from None


def _config_value(path: Path, config: dict[str, Any], key: str) -> Any:
    node: Any = config
    for part in key.split("."):
        if not isinstance(node, dict) or part not in node:
            raise ResultsError(f"{path}: no {key}")
        node = node[part]
    return node


def read_run(run_dir: Path, name: str | None = None) -> Run:
    """One run directory: its config.yaml's arm, seed and env id, and its progress.csv."""
    path = run_dir / "config.yaml"
    try:
        config = yaml.safe_load(path.read_text())
    except (OSError, yaml.YAMLError, UnicodeDecodeError) as e:
        raise ResultsError(f"{path}: not a readable YAML file ({e})") from None
    if not isinstance(config, dict):
        raise ResultsError(f"{path}: expected a mapping, got {type(config).__name__}")
    der = _config_value(path, config, "der.enabled")
    seed = _config_value(path, config, "seed")
    if not isinstance(der, bool) or not isinstance(seed, int):
        raise ResultsError(f"{path}: der.enabled {der!r} must be a bool and seed {seed!r} an integer")
    return Run(
        name=name or str(config.get("run_id") or run_dir.name),
        run_dir=run_dir,
        structure=str(_config_value(path, config, "replay.structure")),
        der=der,
        seed=seed,
        env_id=str(_config_value(path, config, "env.id")),
        columns=read_progress(run_dir / "progress.csv"),
    )


def run_dirs(results_dir: Path) -> list[tuple[str, Path]]:
    """(name, run directory) of every run with a progress.csv: those index.json lists (any status), else
    the immediate sub-directories holding progress.csv and config.yaml."""
    if not results_dir.is_dir():
        raise ResultsError(f"{results_dir}: not a directory")
    index = results_dir / INDEX
    if not index.exists():
        found = [(d.name, d) for d in sorted(results_dir.iterdir())
                 if (d / "progress.csv").is_file() and (d / "config.yaml").is_file()]  # fmt: skip
        if not found:
            raise ResultsError(f"{results_dir}: no runs (no {INDEX}, no sub-directory with progress.csv "
                               "and config.yaml)")  # fmt: skip
        return found
    try:
        entries = json.loads(index.read_text())["runs"]
        listed = [(str(e["name"]), results_dir / str(e["run_dir"])) for e in entries]
    except (OSError, ValueError, KeyError, TypeError) as e:
        raise ResultsError(
            f"{index}: not a readable index (runs with name and run_dir expected: {e})"
        ) from None
    found = [(name, d) for name, d in listed if (d / "progress.csv").is_file()]
    if not found:
        raise ResultsError(f"{index}: none of its {len(listed)} runs has a progress.csv yet")
    return found


def load_results(results_dir: Path) -> Results:
    """Every run of a results directory, grouped into arms; ResultsError for mixed env ids, a seed twice
    in one arm, or no run with a single iteration."""
    arms: dict[ArmKey, list[Run]] = {}
    skipped: list[tuple[str, str]] = []
    runs = [read_run(d, name) for name, d in run_dirs(results_dir)]
    for run in runs:
        if len(run.columns["iteration"]) == 0:
            skipped.append((run.name, "no iterations yet"))
        else:
            arms.setdefault(run.arm, []).append(run)
    if not arms:
        raise ResultsError(f"{results_dir}: none of its {len(runs)} runs has finished an iteration yet")
    env_ids = sorted({r.env_id for seeds in arms.values() for r in seeds})
    if len(env_ids) > 1:
        per_env = [[r for s in arms.values() for r in s if r.env_id == e] for e in env_ids]
        counts = ", ".join(f"{e} ({len(rs)} runs)" for e, rs in zip(env_ids, per_env, strict=True))
        raise ResultsError(f"{results_dir}: runs of more than one env id: {counts}; plot one env at a time")
    for key, seeds in arms.items():
        _one_run_per_seed(results_dir, key, seeds)
        seeds.sort(key=lambda r: r.seed)
    return Results(
        results_dir, env_ids[0], dict(sorted(arms.items(), key=lambda kv: _arm_order(kv[0]))), skipped
    )


def _arm_order(key: ArmKey) -> tuple[int, str, bool]:
    """The paper's structure order, then unknown structures by name; DER before no DER."""
    known = list(STRUCTURE_NAMES)
    return (known.index(key[0]) if key[0] in known else len(known), key[0], not key[1])


def _one_run_per_seed(results_dir: Path, key: ArmKey, seeds: list[Run]) -> None:
    # Two runs of one seed in one arm differ in something else (algorithm, task settings): never average.
    by_seed: dict[int, list[str]] = {}
    for r in seeds:
        by_seed.setdefault(r.seed, []).append(r.name)
    for seed, names in by_seed.items():
        if len(names) > 1:
            raise ResultsError(
                f"{results_dir}: arm {arm_name(key)} has seed {seed} in more than one run "
                f"({', '.join(names)}); keep runs that differ otherwise in separate directories"
            )


# ---- aggregation -----------------------------------------------------------------------------------
def arm_name(key: ArmKey) -> str:
    """`structure/der` or `structure/no_der`: the arm's key in results.json."""
    return f"{key[0]}/{'der' if key[1] else 'no_der'}"


def step_values(xs: np.ndarray, ys: np.ndarray, grid: np.ndarray) -> np.ndarray:
    """A seed's value at each grid x: ys of its last row with xs <= x and a value; NaN before its first
    such row and beyond its last row's x (the seed had not got there)."""
    valid = (xs[None, :] <= grid[:, None]) & ~np.isnan(ys)[None, :]
    last = valid.shape[1] - 1 - np.argmax(valid[:, ::-1], axis=1)
    out = np.where(valid.any(axis=1), ys[last], np.nan)
    out[grid > xs.max()] = np.nan
    return out


def grid_for(seeds: list[Run], x_key: str, points: int) -> np.ndarray:
    """env_steps: `points` values from 0 to the median of the seeds' final env steps; iteration: 1..max."""
    finals = [r.columns[x_key][-1] for r in seeds]
    if x_key == "iteration":
        return np.arange(1, int(max(finals)) + 1, dtype=float)
    return np.linspace(0.0, float(np.median(finals)), points)


def arm_curve(seeds: list[Run], x_key: str, metric: str, points: int) -> Curve:
    """The arm's `metric` against `x_key`: mean and 95% half-width over the seeds at each grid point."""
    grid = grid_for(seeds, x_key, points)
    values = np.array([step_values(r.columns[x_key], r.columns[metric], grid) for r in seeds])
    return Curve(grid, *mean_ci(values))


def curves(results: Results, x_key: str, points: int) -> dict[ArmKey, dict[str, Curve]]:
    """Every arm's curve of every metric against `x_key`."""
    if x_key not in X_AXES:
        raise ValueError(f"x axis must be one of {X_AXES}, got {x_key!r}")
    if points < 2:
        raise ValueError(f"points must be >= 2, got {points}")
    return {k: {m: arm_curve(s, x_key, m, points) for m in METRICS} for k, s in results.arms.items()}


# ---- the table -------------------------------------------------------------------------------------
def final_success(run: Run) -> float:
    """The success rate of the seed's last iteration that has one."""
    values = run.columns["success_rate"][~np.isnan(run.columns["success_rate"])]
    return float(values[-1]) if len(values) else math.nan


def steps_to(run: Run, threshold: float) -> float:
    """env_steps of the seed's first iteration with success_rate >= threshold; NaN if it never got there."""
    hit = np.flatnonzero(run.columns["success_rate"] >= threshold)
    return float(run.columns["env_steps"][hit[0]]) if len(hit) else math.nan


def _stat(values: np.ndarray) -> dict[str, float | int]:
    mean, half, n = mean_ci(values[:, None])
    return {"mean": float(mean[0]), "half_width": float(half[0]), "n": int(n[0])}


def arm_summary(seeds: list[Run]) -> dict[str, Any]:
    """Final success rate over the seeds, and env steps to each threshold over the seeds that reached it."""
    finals = np.array([final_success(r) for r in seeds])
    out: dict[str, Any] = {"seeds": len(seeds), "final_success": _stat(finals)}
    for thr in THRESHOLDS:
        steps = np.array([steps_to(r, thr) for r in seeds])
        reached = steps[~np.isnan(steps)]
        out[f"steps_to_{thr:g}"] = {**_stat(reached), "reached": len(reached), "values": reached.tolist()}
    return out


def summary_table(results: Results) -> list[dict[str, Any]]:
    """One row per structure: each arm's summary (None where the arm is absent) and the DER / no-DER ratio
    of mean env steps to each threshold with its bootstrap interval."""
    rows = []
    for structure in results.structures():
        der, no_der = (results.arms.get((structure, flag)) for flag in (True, False))
        row: dict[str, Any] = {
            "structure": structure,
            "der": arm_summary(der) if der else None,
            "no_der": arm_summary(no_der) if no_der else None,
        }
        for thr in THRESHOLDS:
            key = f"steps_to_{thr:g}"
            num = row["der"][key]["values"] if der else []
            den = row["no_der"][key]["values"] if no_der else []
            ratio, low, high = bootstrap_ratio(np.array(num), np.array(den))
            row[f"ratio_{thr:g}"] = {"ratio": ratio, "low": low, "high": high}
        rows.append(row)
    return rows


def _pm(stat: dict[str, Any], fmt: str) -> str:
    if stat["n"] == 0:
        return "—"
    mean = format(stat["mean"], fmt)
    return mean if math.isnan(stat["half_width"]) else f"{mean} ± {format(stat['half_width'], fmt)}"


def _arm_cells(arm: dict[str, Any] | None) -> list[str]:
    if arm is None:
        return ["no runs"] * (1 + len(THRESHOLDS))
    cells = [f"{_pm(arm['final_success'], '.2f')} (n={arm['seeds']})"]
    for thr in THRESHOLDS:
        st = arm[f"steps_to_{thr:g}"]
        cells.append(f"{_pm(st, ',.0f')} ({st['reached']}/{arm['seeds']} reached)")
    return cells


def markdown_table(rows: list[dict[str, Any]]) -> str:
    """The table of `summary_table` in markdown, with a line on what each column means."""
    head = ["structure", "final success, DER", "final success, no DER"]
    for thr in THRESHOLDS:
        pct = f"{thr:.0%}"
        head += [f"env steps to {pct}, DER", f"env steps to {pct}, no DER", f"DER / no DER to {pct}"]
    lines = ["| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
    for row in rows:
        der, no_der = _arm_cells(row["der"]), _arm_cells(row["no_der"])
        cells = [STRUCTURE_NAMES.get(row["structure"], row["structure"]) + f" (`{row['structure']}`)",
                 der[0], no_der[0]]  # fmt: skip
        for i, thr in enumerate(THRESHOLDS, 1):
            r = row[f"ratio_{thr:g}"]
            ratio = "—" if math.isnan(r["ratio"]) else f"{r['ratio']:.2f} [{r['low']:.2f}, {r['high']:.2f}]"
            cells += [der[i], no_der[i], ratio]
        lines.append("| " + " | ".join(cells) + " |")
    lines += [
        "",
        "Mean ± 95% Student-t half-width over seeds. Final success: each seed's last iteration. Env steps "
        "to X%: the env steps of a seed's first iteration with success rate >= X, over the seeds that "
        "reached it (k/n reached). DER / no DER: the ratio of those mean env steps with a 95% percentile "
        f"bootstrap interval ({BOOTSTRAP_RESAMPLES} resamples of each arm's reaching seeds, seed "
        f"{BOOTSTRAP_SEED}); below 1: DER reached it in fewer env steps; — where either arm has fewer than "
        "2 seeds that reached it.",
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


def results_document(results: Results, curves_by_x: dict[str, dict[ArmKey, dict[str, Curve]]],
                     table: list[dict[str, Any]], command: str) -> dict[str, Any]:  # fmt: skip
    """What results.json holds: the arms and their seeds, every plotted array, the table, the command."""
    arms = {
        arm_name(k): {"structure": k[0], "der": k[1], "runs": [_run_entry(r) for r in seeds]}
        for k, seeds in results.arms.items()
    }
    plotted = {
        x: {
            arm_name(k): {m: _curve_entry(c) for m, c in by_metric.items()} for k, by_metric in by_arm.items()
        }
        for x, by_arm in curves_by_x.items()
    }
    doc = {
        "command": command,
        "env_id": results.env_id,
        "arms": arms,
        "skipped": [{"name": n, "reason": why} for n, why in results.skipped],
        "curves": plotted,
        "table": table,
    }
    return _json_floats(doc)


# ---- the figure ------------------------------------------------------------------------------------
ARM_STYLES = ((True, "DER", "tab:blue"), (False, "no DER", "tab:orange"))


def _panel(ax: Any, structure: str, metric: str, arm_curves: dict[ArmKey, dict[str, Curve]],
           x_key: str) -> tuple[list[Any], list[str]]:  # fmt: skip
    """One panel: each arm's mean line over its shaded 95% band."""
    handles, labels = [], []
    for flag, label, color in ARM_STYLES:
        if (structure, flag) not in arm_curves:
            continue
        c = arm_curves[(structure, flag)][metric]
        (line,) = ax.plot(c.x, c.mean, color=color, lw=1.6)
        band = ax.fill_between(c.x, c.mean - c.half_width, c.mean + c.half_width, color=color, alpha=0.22,
                               lw=0)  # fmt: skip
        handles.append((line, band))
        labels.append(f"{label}: mean, 95% CI")
    ax.set_xlabel(X_LABELS[x_key])
    ax.set_ylabel(METRIC_LABELS[metric])
    ax.grid(alpha=0.3)
    if metric == "success_rate":
        ax.set_ylim(-0.03, 1.03)
    return handles, labels


def plot_figure(results: Results, arm_curves: dict[ArmKey, dict[str, Curve]], x_key: str,
                out_base: Path) -> list[Path]:  # fmt: skip
    """`out_base`.png and .svg: one row per structure, success rate left and mean episode reward right,
    DER and no DER each as the seeds' mean with a shaded 95% band (none where one seed contributes)."""
    from matplotlib import rc_context
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    structures = results.structures()
    fig = Figure(figsize=(11, 3.2 * len(structures) + 0.6), layout="constrained")
    FigureCanvasAgg(fig)
    fig.suptitle(f"{results.env_id}: mean over seeds with a 95% band (Student t)")
    rows = fig.subfigures(len(structures), 1, squeeze=False)[:, 0]
    for subfig, structure in zip(rows, structures, strict=True):
        counts = ", ".join(f"{label} {len(results.arms.get((structure, flag), []))} seeds"
                           for flag, label, _ in ARM_STYLES)  # fmt: skip
        subfig.suptitle(f"{STRUCTURE_NAMES.get(structure, structure)} ({structure}): {counts}")
        axes = subfig.subplots(1, len(METRICS))
        for ax, metric in zip(axes, METRICS, strict=True):
            handles, labels = _panel(ax, structure, metric, arm_curves, x_key)
        axes[0].legend(handles, labels, loc="best", fontsize="small")
    out_base.parent.mkdir(parents=True, exist_ok=True)
    paths = [out_base.with_suffix(".png"), out_base.with_suffix(".svg")]
    with rc_context({"svg.hashsalt": "der-plot"}):  # the same SVG for the same data
        fig.savefig(paths[0], dpi=120)
        fig.savefig(paths[1], metadata={"Date": None})
    return paths
