"""Results of an experiment (`der plot`): run directories read and seeds averaged per arm, for the table
(der/results/table.py) and the figures (der/results/plot.py: success rate left, mean episode
reward right, one row per value of one config key, one line per value of another, mean of the seeds
with a 95% Student-t band). By default the keys are the paper's
Fig. 3/4: a row per replay structure, DER vs no DER; a study grid picks its own (replay.num_shards rows,
der.refresh_interval lines).

Pure: numpy, csv, json and yaml.

An arm is (row value, line value), read from each run's config.yaml; its seeds are its runs. A seed's
value at x is the value of its last iteration with x-column <= x (a step function, no interpolation),
NaN before its first row and past its last one, so each point averages only the seeds that reached it;
rows whose value is empty (an iteration without episodes) are skipped, so the seed keeps its previous
value there. The curves are these raw per-iteration values.

Except past the end of a seed that stopped because it reached its success target (summary.json's reason
says so): it is done, not missing, so it keeps its last value to the end of its arm's curve (the
furthest x any seed of that arm got to; an arm whose seeds all stopped there ends there). Leaving it out
would leave the mean to the seeds still learning, and a curve would fall just as its best seeds
finished. Its extent counts as the arm's longest seed's for where the env-steps axis ends.

The table's success (`smoothed_success`, `der plot --smooth K`, default 3) is a seed's success over
a window of its last K iterations' episodes, episode-weighted: an iteration holds some 25-30 episodes,
too few for one iteration's rate to say whether a seed has got to 50%.
"""

from __future__ import annotations

import csv
import itertools
import json
import math
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import yaml

from shared.config import SUCCESS_STOP

INDEX = "index.json"
X_AXES = ("env_steps", "iteration")
METRICS = ("success_rate", "episode_reward_mean")
COLUMNS = ("iteration", "env_steps", *METRICS)
EPISODES = "episodes_this_iter"  # read where progress.csv has it (older runs' have not): the success weights
# Read where progress.csv has them, for the per-run table (der/results/runs.py): what DER had to work with.
DIAGNOSTICS = ("pool_episodes", "zone_pool_total", "zone_human_total", "sampled_human_share",
               "sampled_pool_share")  # fmt: skip
THRESHOLDS = (0.5, 0.8)
DEFAULT_SMOOTH = 3  # iterations in the window of the table's success (der plot --smooth)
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

STRUCTURE_KEY, DER_KEY = "replay.structure", "der.enabled"
DEFAULT_ROWS, DEFAULT_LINES = STRUCTURE_KEY, DER_KEY
# results.json's names of the paper's keys (in arms and table rows); any other key goes by itself.
FIELDS = {STRUCTURE_KEY: "structure", DER_KEY: "der"}
LINE_COLORS = ("tab:blue", "tab:orange", "tab:green", "tab:red", "tab:purple", "tab:brown", "tab:pink",
               "tab:gray", "tab:olive", "tab:cyan")  # fmt: skip

Value = str | bool | int | float  # a row or line value: a config key's scalar
ArmKey = tuple[Value, Value]  # (row value, line value); by default (replay.structure, der.enabled)


class ResultsError(ValueError):
    """A results directory that cannot be plotted; the message names the file and the problem."""


@dataclass(frozen=True)
class Run:
    """One seed of one arm: its config's row and line values, seed and env id, and its progress.csv columns
    (rows in iteration order)."""

    name: str
    run_dir: Path
    row: Value
    line: Value
    seed: int
    env_id: str
    columns: dict[str, np.ndarray]  # COLUMNS (EPISODES, DIAGNOSTICS where present) -> floats; NaN where empty
    stop: str | None = None  # summary.json's stop reason; None while the run has no summary.json

    @property
    def arm(self) -> ArmKey:
        return (self.row, self.line)

    @property
    def reached_target(self) -> bool:
        """It stopped at its success target (the learner's reason begins with SUCCESS_STOP)."""
        return self.stop is not None and self.stop.split(" ", 1)[0] == SUCCESS_STOP


@dataclass(frozen=True)
class Results:
    """A results directory's runs grouped into arms (one env id) by the config keys of the rows and of the
    lines, and the runs skipped with the reason."""

    results_dir: Path
    env_id: str
    arms: dict[ArmKey, list[Run]]
    skipped: list[tuple[str, str]] = field(default_factory=list)
    rows_key: str = DEFAULT_ROWS
    lines_key: str = DEFAULT_LINES

    @property
    def paired(self) -> bool:
        """Lines are DER vs no DER (the paper's): both drawn and tabled even without runs, and compared."""
        return self.lines_key == DER_KEY

    def rows(self) -> list[Value]:
        return ordered(self.rows_key, {row for row, _ in self.arms})

    def lines(self) -> list[Value]:
        present = {line for _, line in self.arms}
        return ordered(self.lines_key, (present | {True, False}) if self.paired else present)


@dataclass(frozen=True)
class Curve:
    """One arm's metric on a grid: the seeds' mean, the 95% half-width and the seeds contributing."""

    x: np.ndarray
    mean: np.ndarray
    half_width: np.ndarray
    n: np.ndarray


# ---- keys: order and labels ------------------------------------------------------------------------
def ordered(key: str, values: set[Value]) -> list[Value]:
    """A key's values in plotting order: replay structures in the paper's order (unknown ones after, by
    name), DER before no DER, numbers ascending, anything else by its text."""
    if key == STRUCTURE_KEY:
        known = [s for s in STRUCTURE_NAMES if s in values]
        return known + sorted(values - set(known), key=value_text)
    if key == DER_KEY:
        return sorted(values, key=lambda v: not v)
    if all(isinstance(v, (int, float)) and not isinstance(v, bool) for v in values):
        return sorted(values)
    return sorted(values, key=value_text)


def value_text(value: Value) -> str:
    """A value as config.yaml spells it (true/false for a bool)."""
    return str(value).lower() if isinstance(value, bool) else str(value)


def label(key: str, value: Value) -> str:
    """A value's name in the figures and the table: the paper's structure names, DER / no DER, else
    key=value (e.g. der.refresh_interval=1000)."""
    if key == STRUCTURE_KEY:
        return STRUCTURE_NAMES.get(str(value), str(value))
    if key == DER_KEY:
        return "DER" if value else "no DER"
    return f"{key}={value_text(value)}"


def heading(key: str, value: Value, quote: str = "") -> str:
    """A row's title: its label, and a paper structure name followed by the structure's config name."""
    if key == STRUCTURE_KEY:
        return f"{label(key, value)} ({quote}{value}{quote})"
    return label(key, value)


def arm_name(key: ArmKey, rows_key: str = DEFAULT_ROWS, lines_key: str = DEFAULT_LINES) -> str:
    """The arm's key in results.json: `structure/der` or `structure/no_der` for the paper's keys, else
    `row_key=value/line_key=value` (e.g. `replay.num_shards=2/der.refresh_interval=1000`)."""

    def part(k: str, value: Value) -> str:
        if k == STRUCTURE_KEY:
            return str(value)
        if k == DER_KEY:
            return "der" if value else "no_der"
        return f"{k}={value_text(value)}"

    return f"{part(rows_key, key[0])}/{part(lines_key, key[1])}"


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


RANK_EXACT_MAX = 100_000  # splits enumerated for the exact rank test; beyond, RANK_RESAMPLES random ones
RANK_RESAMPLES = 20_000


def rank_test(a: np.ndarray, b: np.ndarray, seed: int = BOOTSTRAP_SEED) -> tuple[float, float]:
    """Mann-Whitney comparison of two arms' per-seed env steps to a threshold, inf for a seed that never
    reached it (slower than any that did; two such seeds tie): (the share of (a, b) seed pairs where a got
    there first, ties counting half; the two-sided permutation p-value of that share: the fraction of the
    ways to split the pooled seeds into groups of these sizes whose share is at least as far from 1/2).
    Exact up to RANK_EXACT_MAX splits, else over RANK_RESAMPLES random ones (fixed seed). NaN for both
    when either arm has fewer than 2 seeds."""
    a, b = np.asarray(a, dtype=float), np.asarray(b, dtype=float)
    if len(a) < 2 or len(b) < 2:
        return math.nan, math.nan
    pooled = np.concatenate([a, b])
    n, k = len(pooled), len(a)
    # pair scores of pooled[i] against pooled[j]: 1 if i is first, 1/2 on a tie (inf == inf included)
    wins = (pooled[:, None] < pooled[None, :]) + 0.5 * (pooled[:, None] == pooled[None, :])

    def share(idx: np.ndarray) -> np.ndarray:  # rows of a-group indices -> their pair share
        mask = np.zeros((len(idx), n), dtype=bool)
        np.put_along_axis(mask, idx, True, axis=1)
        return np.einsum("si,ij,sj->s", mask.astype(float), wins, (~mask).astype(float)) / (k * (n - k))

    observed = float(share(np.arange(k)[None, :])[0])
    if math.comb(n, k) <= RANK_EXACT_MAX:
        splits = np.array(list(itertools.combinations(range(n), k)))
    else:
        rng = np.random.default_rng(seed)
        splits = np.argsort(rng.random((RANK_RESAMPLES, n)), axis=1)[:, :k]
    far = np.abs(share(splits) - 0.5) >= abs(observed - 0.5) - 1e-12
    return observed, float(far.mean())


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
    """progress.csv's COLUMNS, and EPISODES and DIAGNOSTICS where it has those columns, as float arrays
    sorted by iteration; empty metric and diagnostic cells become NaN."""
    try:
        with open(path, newline="") as f:
            reader = csv.DictReader(f)
            missing = [c for c in COLUMNS if c not in (reader.fieldnames or COLUMNS)]
            if missing:
                raise ResultsError(f"{path}: no column {', '.join(missing)} (columns: {reader.fieldnames})")
            optional = [c for c in (EPISODES, *DIAGNOSTICS) if c in (reader.fieldnames or ())]
            columns = [*COLUMNS, *optional]
            raw = list(reader)
    except (OSError, csv.Error, UnicodeDecodeError) as e:
        raise ResultsError(f"{path}: not a readable CSV ({e})") from None
    if raw and None in raw[-1].values():  # a running learner's row half written: read it next time
        raw.pop()
    rows = [[_cell(path, line, row, c) for c in columns] for line, row in enumerate(raw, 2)]
    data = np.array(rows, dtype=float).reshape(len(rows), len(columns))
    data = data[np.argsort(data[:, 0], kind="stable")]
    return {c: data[:, i] for i, c in enumerate(columns)}


def _cell(path: Path, line: int, row: dict[str, Any], column: str) -> float:
    text = (row.get(column) or "").strip()
    if not text and (column in METRICS or column in DIAGNOSTICS):
        return math.nan
    try:
        return float(text)
    except ValueError:
        raise ResultsError(f"{path}: line {line}: {column} {text!r} is not a number") from None


def _config_value(path: Path, config: dict[str, Any], key: str, why: str = "") -> Any:
    node: Any = config
    for part in key.split("."):
        if not isinstance(node, dict) or part not in node:
            raise ResultsError(f"{path}: no {key}{why}")
        node = node[part]
    return node


def _group_value(path: Path, config: dict[str, Any], key: str) -> Value:
    """The value of a key that runs are grouped by: a string, bool or number (der.enabled a bool)."""
    value = _config_value(path, config, key, " (runs are grouped by it, so every run's config needs it)")
    if key == DER_KEY and not isinstance(value, bool):
        raise ResultsError(f"{path}: {key} {value!r} must be a bool")
    if not isinstance(value, (str, bool, int, float)):
        raise ResultsError(f"{path}: {key} {value!r} is not a string, bool or number to group runs by")
    return value


def read_run(run_dir: Path, name: str | None = None, rows_key: str = DEFAULT_ROWS,
             lines_key: str = DEFAULT_LINES) -> Run:  # fmt: skip
    """One run directory: its config.yaml's row and line values, seed and env id, and its progress.csv."""
    path = run_dir / "config.yaml"
    try:
        config = yaml.safe_load(path.read_text())
    except (OSError, yaml.YAMLError, UnicodeDecodeError) as e:
        raise ResultsError(f"{path}: not a readable YAML file ({e})") from None
    if not isinstance(config, dict):
        raise ResultsError(f"{path}: expected a mapping, got {type(config).__name__}")
    row, line = _group_value(path, config, rows_key), _group_value(path, config, lines_key)
    seed = _config_value(path, config, "seed")
    if not isinstance(seed, int) or isinstance(seed, bool):
        raise ResultsError(f"{path}: seed {seed!r} must be an integer")
    return Run(
        name=name or str(config.get("run_id") or run_dir.name),
        run_dir=run_dir,
        row=row,
        line=line,
        seed=seed,
        env_id=str(_config_value(path, config, "env.id")),
        columns=read_progress(run_dir / "progress.csv"),
        stop=read_stop_reason(run_dir / "summary.json"),
    )


STOP_TEXT_MAX = 120


def read_stop_reason(path: Path) -> str | None:
    """summary.json's `reason` (why the learner stopped), cut to STOP_TEXT_MAX characters; None without a
    summary.json (a run not finished); a note saying so for one that cannot be read or has no reason."""
    if not path.exists():
        return None
    try:
        reason = json.loads(path.read_text()).get("reason")
    except (OSError, ValueError, UnicodeDecodeError, AttributeError):
        return f"({path.name} not readable)"
    if not isinstance(reason, str) or not reason.strip():
        return f"({path.name} has no reason)"
    text = " ".join(reason.split())
    return text if len(text) <= STOP_TEXT_MAX else text[: STOP_TEXT_MAX - 1] + "…"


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


def load_results(results_dir: Path, rows_key: str = DEFAULT_ROWS, lines_key: str = DEFAULT_LINES) -> Results:
    """Every run of a results directory, grouped into arms by its values of `rows_key` and `lines_key`;
    ResultsError for a run without either key, mixed env ids, a seed twice in one arm, or no run with a
    single iteration."""
    if rows_key == lines_key:
        raise ValueError(f"rows and lines must be two different keys, got {rows_key!r} twice")
    arms: dict[ArmKey, list[Run]] = {}
    skipped: list[tuple[str, str]] = []
    runs = [read_run(d, name, rows_key, lines_key) for name, d in run_dirs(results_dir)]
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
        _one_run_per_seed(results_dir, arm_name(key, rows_key, lines_key), seeds)
        seeds.sort(key=lambda r: r.seed)
    rows, lines = ordered(rows_key, {k[0] for k in arms}), ordered(lines_key, {k[1] for k in arms})
    in_order = sorted(arms.items(), key=lambda kv: (rows.index(kv[0][0]), lines.index(kv[0][1])))
    return Results(results_dir, env_ids[0], dict(in_order), skipped, rows_key, lines_key)


def _one_run_per_seed(results_dir: Path, arm: str, seeds: list[Run]) -> None:
    # Two runs of one seed in one arm differ in something else (algorithm, task settings): never average.
    by_seed: dict[int, list[str]] = {}
    for r in seeds:
        by_seed.setdefault(r.seed, []).append(r.name)
    for seed, names in by_seed.items():
        if len(names) > 1:
            raise ResultsError(
                f"{results_dir}: arm {arm} has seed {seed} in more than one run "
                f"({', '.join(names)}); keep runs that differ otherwise in separate directories"
            )


# ---- the table's success: a window of iterations -------------------------------------------------
def check_smooth(window: Any) -> int:
    """The window of `smoothed_success`: an int >= 1, else ValueError."""
    if isinstance(window, bool) or not isinstance(window, (int, np.integer)) or window < 1:
        raise ValueError(f"the success window (--smooth) must be an integer >= 1, got {window!r}")
    return int(window)


def episode_weights(run: Run) -> np.ndarray:
    """Each iteration's weight in `smoothed_success`: its episodes_this_iter, 0 where it has no success
    rate; 1 for every iteration with one where progress.csv has no episodes_this_iter (older runs)."""
    has_rate = ~np.isnan(run.columns["success_rate"])
    episodes = run.columns.get(EPISODES, np.ones(len(has_rate)))
    return np.where(has_rate & (episodes > 0), episodes, 0.0)


def smoothed_success(run: Run, window: int = DEFAULT_SMOOTH) -> np.ndarray:
    """A seed's success at each of its iterations (progress.csv's rows in iteration order) over the
    episodes of a window of iterations: at row i, sum(success_rate * episodes_this_iter) /
    sum(episodes_this_iter) over rows i-window+1..i. Iterations without episodes (episodes_this_iter 0,
    which the learner writes with a success rate of 0.0) or with an empty success_rate are left out.
    The first window-1 rows take the rows there are so far (row 1 its own rate, row 2 rows 1-2, ...), so
    a short run has values too. NaN where the window holds no episodes.

    A progress.csv without episodes_this_iter (older runs) weighs every iteration with a success rate the
    same: the window's plain mean of rates. window=1: each iteration's own success rate (NaN where it has
    no episodes), the per-iteration numbers.
    """
    window = check_smooth(window)
    rate, weight = run.columns["success_rate"], episode_weights(run)
    if len(rate) == 0:
        return np.array([])
    if window == 1:  # each iteration alone: its rate as written, with no arithmetic on it
        return np.where(weight > 0, rate, np.nan)
    num = _window_sums(np.where(weight > 0, rate * weight, 0.0), window)
    den = _window_sums(weight, window)
    return np.divide(num, den, out=np.full(len(rate), np.nan), where=den > 0)


def _window_sums(values: np.ndarray, window: int) -> np.ndarray:
    """At each i, the sum of values[i-window+1..i] (those there are before index window-1)."""
    padded = np.concatenate([np.zeros(window - 1), values])
    return np.lib.stride_tricks.sliding_window_view(padded, window).sum(axis=1)


# ---- aggregation -----------------------------------------------------------------------------------
def step_values(xs: np.ndarray, ys: np.ndarray, grid: np.ndarray, hold: bool = False) -> np.ndarray:
    """A seed's value at each grid x: ys of its last row with xs <= x and a value; NaN before its first
    such row and beyond its last row's x (the seed had not got there), unless `hold` (a seed that
    reached its target: its last value goes on)."""
    valid = (xs[None, :] <= grid[:, None]) & ~np.isnan(ys)[None, :]
    last = valid.shape[1] - 1 - np.argmax(valid[:, ::-1], axis=1)
    out = np.where(valid.any(axis=1), ys[last], np.nan)
    if not hold:
        out[grid > xs.max()] = np.nan
    return out


def extents(seeds: list[Run], x_key: str) -> list[float]:
    """How far along `x_key` each seed counts: its last row's x, or the arm's largest for a seed that
    reached its target (it would have held its value that far)."""
    finals = [float(r.columns[x_key][-1]) for r in seeds]
    return [max(finals) if r.reached_target else f for r, f in zip(seeds, finals, strict=True)]


def grid_for(seeds: list[Run], x_key: str, points: int) -> np.ndarray:
    """env_steps: `points` values from 0 to the median of the seeds' extents; iteration: 1..max."""
    ends = extents(seeds, x_key)
    if x_key == "iteration":
        return np.arange(1, int(max(ends)) + 1, dtype=float)
    return np.linspace(0.0, float(np.median(ends)), points)


def arm_curve(seeds: list[Run], x_key: str, metric: str, points: int) -> Curve:
    """The arm's `metric` against `x_key`: mean and 95% half-width over the seeds at each grid point."""
    grid = grid_for(seeds, x_key, points)
    values = np.array([step_values(r.columns[x_key], r.columns[metric], grid, r.reached_target)
                       for r in seeds])  # fmt: skip
    return Curve(grid, *mean_ci(values))


def curves(results: Results, x_key: str, points: int) -> dict[ArmKey, dict[str, Curve]]:
    """Every arm's curve of every metric against `x_key`."""
    if x_key not in X_AXES:
        raise ValueError(f"x axis must be one of {X_AXES}, got {x_key!r}")
    if points < 2:
        raise ValueError(f"points must be >= 2, got {points}")
    return {k: {m: arm_curve(s, x_key, m, points) for m in METRICS} for k, s in results.arms.items()}
