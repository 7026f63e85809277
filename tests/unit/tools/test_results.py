"""`der plot`: curves, table and figures of synthetic run directories, against a naive loop over the CSVs."""

from __future__ import annotations

import csv
import json
import math
import re
import shlex
import statistics
from pathlib import Path

import numpy as np
import pytest
import yaml

from der.results.load import (
    ResultsError,
    bootstrap_ratio,
    label,
    load_results,
    mean_ci,
    ordered,
    rank_test,
    smoothed_success,
    t_quantile,
)
from der.results.table import final_success, markdown_table, steps_to, summary_table
from tests.support.result_runs import ENV, naive_rank, plot, write_run

pytestmark = pytest.mark.unit


POINTS = 7


# (structure, der) -> per seed: (env_steps, success_rate) of each iteration; None: an iteration without
# episodes (empty success_rate and reward). Different lengths; none/der seed 2 never reaches 80%.
RUNS = {
    ("none", True): [
        ([100, 250, 400, 600, 800], [0.0, 0.3, 0.6, 0.85, 0.9]),
        ([120, 260, 390, 510], [0.1, 0.5, 0.7, 0.82]),
        ([90, 200, 330, 480, 620, 700], [0.0, None, 0.4, 0.55, 0.7, 0.75]),
    ],
    ("none", False): [
        ([150, 300, 450, 600, 750, 900, 1050], [0.0, 0.1, 0.2, 0.4, 0.5, 0.7, 0.8]),
        ([140, 280, 420, 560, 700, 840], [0.0, 0.2, 0.3, 0.5, 0.6, 0.85]),
        ([160, 320, 480, 640, 800], [0.0, 0.1, 0.45, 0.6, 0.9]),
    ],
    ("all_shots_all", True): [
        ([100, 200, 300, 400], [0.2, 0.6, 0.8, 0.95]),
        ([110, 230, 350], [0.3, 0.55, 0.9]),
        ([95, 190, 285, 380, 475], [0.1, 0.4, 0.7, 0.85, 1.0]),
    ],
    ("all_shots_all", False): [
        ([130, 260, 390, 520, 650], [0.1, 0.3, 0.5, 0.7, 0.9]),
        ([120, 240, 360, 480], [0.0, 0.35, 0.6, 0.8]),
        ([140, 280, 420, 560, 700, 840], [0.05, 0.2, 0.4, 0.65, 0.85, 0.9]),
    ],
}


def write_experiment(root: Path) -> Path:
    for (structure, der), seeds in RUNS.items():
        for seed, (steps, success) in enumerate(seeds):
            name = f"{structure}-{'der' if der else 'noder'}-s{seed}"
            write_run(root / name, structure, der, seed, steps, success)
    return root


@pytest.fixture(scope="module")
def plotted(tmp_path_factory):
    """One `der plot` of the synthetic experiment: its directory, results.json, results.md and stdout."""
    root = write_experiment(tmp_path_factory.mktemp("experiment"))
    out = root / "plots"
    assert plot([str(root), "--out", str(out), "--points", str(POINTS)]) == 0
    return root, out, json.loads((out / "results.json").read_text()), (out / "results.md").read_text()


@pytest.fixture(scope="module")
def plotted_k1(plotted):
    """The same experiment with `--smooth 1` (each iteration's own success rate: the per-iteration numbers)
    and the iteration figure only."""
    root = plotted[0]
    out = root / "plots-k1"
    argv = [str(root), "--out", str(out), "--points", str(POINTS), "--x", "iteration", "--smooth", "1"]
    assert plot(argv) == 0
    return root, out, json.loads((out / "results.json").read_text()), (out / "results.md").read_text()


# ---- the naive reference: a loop over progress.csv rows -------------------------------------------
def csv_rows(run_dir: Path) -> list[dict[str, str]]:
    with open(run_dir / "progress.csv", newline="") as f:
        return list(csv.DictReader(f))


def arm_dirs(root: Path, structure: str, der: bool) -> list[Path]:
    return sorted(root.glob(f"{structure}-{'der' if der else 'noder'}-s*"))


def naive_point(seeds: list[list[dict[str, str]]], x_col: str, metric: str, x: float):
    """Mean, half-width and n at x: each seed that got to x gives its last row's value with x_col <= x."""
    values = []
    for rows in seeds:
        if x > float(rows[-1][x_col]):
            continue
        value = None
        for row in rows:
            if float(row[x_col]) <= x and row[metric] != "":
                value = float(row[metric])
        if value is not None:
            values.append(value)
    n = len(values)
    mean = statistics.mean(values) if n else None
    half = t_quantile(n - 1) * statistics.stdev(values) / math.sqrt(n) if n >= 2 else None
    return mean, half, n


def approx_or_none(value):
    return None if value is None else pytest.approx(value, rel=1e-9, abs=1e-9)


def naive_smoothed(rows: list[dict[str, str]], k: int) -> list[float | None]:
    """Each row's success over the episodes of rows i-k+1..i (those there are), episode-weighted; rows
    with an empty success_rate or 0 episodes_this_iter left out, and every row weighing 1 without that
    column; None where the window has no episodes."""
    out = []
    for i in range(len(rows)):
        num = den = 0.0
        for row in rows[max(0, i - k + 1) : i + 1]:
            weight = float(row["episodes_this_iter"]) if "episodes_this_iter" in row else 1.0
            if row["success_rate"] == "" or weight == 0:
                continue
            num += float(row["success_rate"]) * weight
            den += weight
        out.append(num / den if den else None)
    return out


def naive_summary(seeds: list[list[dict[str, str]]], k: int) -> dict:
    """Each seed's final success (its last iteration's smoothed success, or the last one there is) and
    env steps to 50% and 80% (its first iteration with smoothed success >= X), by a loop."""
    finals, steps = [], {0.5: [], 0.8: []}
    for rows in seeds:
        smoothed = naive_smoothed(rows, k)
        finals.append([v for v in smoothed if v is not None][-1])
        for thr, reached in steps.items():
            hit = [r["env_steps"] for r, v in zip(rows, smoothed, strict=True) if v is not None and v >= thr]
            reached += [float(x) for x in hit[:1]]
    return {"finals": finals, "steps": steps}


def assert_summary_is_naive(summary: dict, seeds: list[list[dict[str, str]]], k: int) -> None:
    expected = naive_summary(seeds, k)
    finals = expected["finals"]
    assert summary["seeds"] == len(seeds) and summary["final_success"]["n"] == len(finals)
    assert summary["final_success"]["mean"] == pytest.approx(statistics.mean(finals), rel=1e-9, abs=1e-12)
    half = t_quantile(len(finals) - 1) * statistics.stdev(finals) / math.sqrt(len(finals))
    assert summary["final_success"]["half_width"] == pytest.approx(half, rel=1e-9, abs=1e-12)
    for thr, values in expected["steps"].items():
        st = summary[f"steps_to_{thr:g}"]
        assert st["values"] == values and st["reached"] == len(values)
        if values:
            assert st["mean"] == pytest.approx(statistics.mean(values))


@pytest.mark.parametrize("x_col", ["env_steps", "iteration"])
@pytest.mark.parametrize("metric", ["success_rate", "episode_reward_mean"])
def test_plotted_means_and_cis_equal_a_loop_over_the_csv_rows(plotted, x_col, metric):
    root, _, doc, _ = plotted
    assert len(doc["curves"][x_col]) == 4
    for (structure, der), _ in RUNS.items():
        seeds = [csv_rows(d) for d in arm_dirs(root, structure, der)]
        finals = [float(rows[-1][x_col]) for rows in seeds]
        if x_col == "env_steps":
            grid = [statistics.median(finals) * k / (POINTS - 1) for k in range(POINTS)]
        else:
            grid = list(range(1, int(max(finals)) + 1))
        curve = doc["curves"][x_col][f"{structure}/{'der' if der else 'no_der'}"][metric]
        assert curve["x"] == pytest.approx(grid)
        expected = [naive_point(seeds, x_col, metric, x) for x in grid]
        assert curve["mean"] == [approx_or_none(m) for m, _, _ in expected]
        assert curve["half_width"] == [approx_or_none(h) for _, h, _ in expected]
        assert curve["n"] == [n for _, _, n in expected]
        if x_col == "iteration":  # the longest seed goes on alone: a mean, no band
            assert curve["n"][-1] == 1 and curve["mean"][-1] is not None and curve["half_width"][-1] is None


def test_the_env_steps_grid_ends_at_the_median_so_the_longest_seeds_go_alone_only_past_it(plotted):
    _, _, doc, _ = plotted
    curve = doc["curves"]["env_steps"]["none/der"]["success_rate"]
    assert curve["x"][-1] == 700  # median of 800, 510, 700
    assert curve["n"][0] == 0 and curve["mean"][0] is None  # no seed has a row at 0 env steps
    assert curve["n"][-1] == 2  # seed 1 stopped at 510
    reward = doc["curves"]["env_steps"]["none/der"]["episode_reward_mean"]
    assert reward["n"][2] == 3  # at 233.3: seed 2's empty row (200) keeps its value of 90 env steps


def test_steps_to_50_and_80_percent_by_hand_with_smooth_1_the_per_iteration_numbers(plotted_k1):
    _, _, doc, md = plotted_k1
    assert doc["smooth"] == 1
    rows = {r["structure"]: r for r in doc["table"]}
    der, no_der = rows["none"]["der"], rows["none"]["no_der"]
    assert der["seeds"] == 3
    assert der["steps_to_0.5"]["values"] == [400, 260, 480] and der["steps_to_0.5"]["reached"] == 3
    assert der["steps_to_0.8"]["values"] == [600, 510] and der["steps_to_0.8"]["reached"] == 2
    assert der["steps_to_0.8"]["mean"] == pytest.approx(555)
    assert der["steps_to_0.8"]["half_width"] == pytest.approx(
        12.706204736 * statistics.stdev([600, 510]) / 2**0.5
    )
    assert no_der["steps_to_0.5"]["values"] == [750, 560, 640]
    assert no_der["steps_to_0.8"]["values"] == [1050, 840, 800]
    assert der["final_success"]["mean"] == pytest.approx((0.9 + 0.82 + 0.75) / 3)
    assert der["final_success"]["n"] == 3
    assert rows["all_shots_all"]["der"]["steps_to_0.8"]["values"] == [300, 350, 380]
    assert "(2/3 reached)" in md and "555 ± 572 (2/3 reached)" in md
    assert "below 1: DER reached it in fewer env steps" in md
    assert "success over the last 1 iteration's episodes (each iteration's own success rate, --smooth 1" in md
    assert "no episodes_this_iter column" not in md  # weights do not matter to a window of one


def test_the_default_window_of_3_iterations_by_hand(plotted):
    _, _, doc, md = plotted
    assert doc["smooth"] == 3 and len(doc["equal_weight_runs"]) == 12  # no episodes_this_iter: weights 1
    der = doc["table"][0]["der"]  # none/der, each seed's mean of its last 3 iterations' rates
    # seed 0: 0, .15, .3, .5833, .7833; seed 1: .1, .3, .4333, .6733; seed 2 (iteration 2 empty): 0, 0, .2,
    # .475, .55, .6667. A seed's first iterations take those so far.
    assert der["steps_to_0.5"]["values"] == [600, 510, 620]
    assert der["steps_to_0.8"]["values"] == [] and der["steps_to_0.8"]["reached"] == 0
    finals = [(0.6 + 0.85 + 0.9) / 3, (0.5 + 0.7 + 0.82) / 3, (0.55 + 0.7 + 0.75) / 3]
    assert der["final_success"]["mean"] == pytest.approx(statistics.mean(finals))
    assert "success over the last 3 iterations' episodes, episode-weighted (--smooth 3)" in md
    assert "12 of the runs have no episodes_this_iter column (older runs)" in md
    assert "(0/3 reached)" in md and "The curves in the figures are raw per-iteration values;" in md


@pytest.mark.parametrize("k", [1, 2, 3, 5])
def test_the_table_equals_a_loop_over_the_csv_rows_for_any_window(plotted, k):
    root = plotted[0]
    table = summary_table(load_results(root), smooth=k)
    for row in table:
        for der in (True, False):
            seeds = [csv_rows(d) for d in arm_dirs(root, row["structure"], der)]
            assert_summary_is_naive(row["der" if der else "no_der"], seeds, k)


def test_the_curves_stay_raw_whatever_the_window(plotted, plotted_k1):
    _, out, doc, _ = plotted
    _, out_k1, doc_k1, _ = plotted_k1
    assert doc_k1["curves"]["iteration"] == doc["curves"]["iteration"]
    assert (out_k1 / "results_iteration.svg").read_bytes() == (out / "results_iteration.svg").read_bytes()
    assert doc_k1["table"] != doc["table"]


def test_the_rank_test_equals_a_loop_over_every_split(monkeypatch):
    inf = math.inf
    cases = [([1, 2, 3], [4, 5, 6]), ([4, 5, 6], [1, 2, 3]), ([1, 2, inf], [3, inf, inf]),
             ([100, 250, 250, 400], [250, 300, inf]), ([inf, inf], [inf, inf, inf]),
             ([5, 1, 9, 2, 7], [3, 8, 4])]  # fmt: skip
    for a, b in cases:
        assert rank_test(np.array(a, float), np.array(b, float)) == pytest.approx(naive_rank(a, b))
    assert rank_test(np.array([1.0, 2, 3]), np.array([4.0, 5, 6])) == pytest.approx((1.0, 0.1))  # 2 of 20
    assert all(math.isnan(v) for v in rank_test(np.array([1.0]), np.array([2.0, 3.0])))
    # Past RANK_EXACT_MAX splits it draws random ones (fixed seed): close to the exact value, and the same
    # every time.
    a, b = [1.0, 3, 4, 8, 9], [2.0, 5, 6, 7, 10]  # 252 splits
    exact = naive_rank(a, b)
    monkeypatch.setattr("der.results.load.RANK_EXACT_MAX", 100)
    drawn = rank_test(np.array(a), np.array(b))
    assert drawn[0] == exact[0] and abs(drawn[1] - exact[1]) < 0.02
    assert rank_test(np.array(a), np.array(b)) == drawn


def test_the_bootstrap_ratio_is_deterministic_and_brackets_the_point_ratio(plotted_k1):
    root, _, doc, md = plotted_k1
    ratio = doc["table"][0]["ratio_0.5"]  # none: DER 380 mean env steps, no DER 650
    assert doc["table"][0]["structure"] == "none"
    assert ratio["ratio"] == pytest.approx(380 / 650)
    assert ratio["low"] < ratio["ratio"] < ratio["high"]
    again = summary_table(load_results(root), smooth=1)[0]["ratio_0.5"]
    assert again == ratio
    assert bootstrap_ratio(np.array([400.0, 260, 480]), np.array([750.0, 560, 640])) == (
        ratio["ratio"], ratio["low"], ratio["high"])  # fmt: skip
    assert f"{ratio['ratio']:.2f} [{ratio['low']:.2f}, {ratio['high']:.2f}]" in md
    assert all(math.isnan(v) for v in bootstrap_ratio(np.array([1.0]), np.array([1.0, 2.0])))


def test_pngs_and_svgs_are_written_and_the_command_is_recorded(plotted, capsys):
    root, out, doc, md = plotted
    for x in ("env_steps", "iteration"):
        png = (out / f"results_{x}.png").read_bytes()
        assert png.startswith(b"\x89PNG") and len(png) > 10_000
        assert (out / f"results_{x}.svg").stat().st_size > 10_000
    command = f"der plot {root} --out {out} --x both --points {POINTS} --smooth 3"
    assert doc["command"] == command and f"`{command}`" in md


def test_cli_prints_the_table_and_the_paths(tmp_path, capsys):
    root = write_experiment(tmp_path / "exp")
    assert plot([str(root), "--x", "iteration"]) == 0
    stdout = capsys.readouterr().out
    assert "| No Human Demos (`none`) |" in stdout
    assert f"wrote {root / 'results_iteration.png'}" in stdout and f"wrote {root / 'results.json'}" in stdout
    assert not (root / "results_env_steps.png").exists()


def test_index_json_is_honoured(tmp_path):
    root = tmp_path / "exp"
    listed = write_run(root / "a", "none", True, 0, [100, 200], [0.2, 0.6])
    write_run(tmp_path / "elsewhere" / "b", "none", True, 1, [100, 200, 300], [0.1, 0.3, 0.9])
    write_run(root / "unlisted", "none", False, 0, [100], [0.5])
    runs = [
        {"name": "a", "run_dir": "a", "params": {"seed": 0}, "status": "done"},
        {
            "name": "b",
            "run_dir": str(tmp_path / "elsewhere" / "b"),
            "params": {"seed": 1},
            "status": "running",
        },
        {"name": "c", "run_dir": "c", "params": {"seed": 2}, "status": "pending"},
    ]
    (root / "index.json").write_text(json.dumps({"runs": runs}))
    results = load_results(root)
    assert list(results.arms) == [("none", True)]
    assert [(r.name, r.run_dir) for r in results.arms[("none", True)]] == [
        ("a", listed), ("b", tmp_path / "elsewhere" / "b")]  # fmt: skip


def test_a_run_without_iterations_yet_is_skipped_and_a_half_written_row_ignored(tmp_path):
    root = write_experiment(tmp_path / "exp")
    write_run(root / "just-started", "none", True, 7, [], [])
    running = write_run(root / "running", "none", False, 7, [100, 200], [0.1, 0.2])
    with open(running / "progress.csv", "a") as f:
        f.write("3,15.0,3")  # the learner is writing iteration 3
    results = load_results(root)
    assert results.skipped == [("just-started", "no iterations yet")]
    assert len(results.arms[("none", True)]) == 3
    assert results.arms[("none", False)][-1].columns["iteration"].tolist() == [1, 2]


def test_mixed_env_ids_give_exit_code_2_naming_them(tmp_path, capsys):
    root = write_experiment(tmp_path / "exp")
    write_run(root / "other", "none", True, 5, [100], [0.1], env_id="LapJoint-v0")
    assert plot([str(root)]) == 2
    err = capsys.readouterr().err
    assert err.startswith("error: ") and f"{ENV} (12 runs)" in err and "LapJoint-v0 (1 runs)" in err


def test_an_empty_dir_gives_exit_code_2(tmp_path, capsys):
    assert plot([str(tmp_path)]) == 2
    err = capsys.readouterr().err
    assert err.startswith(f"error: {tmp_path}: no runs") and "Traceback" not in err


def test_a_bad_csv_gives_exit_code_2_naming_the_file(tmp_path, capsys):
    run = write_run(tmp_path / "r", "none", True, 0, [100, 200], [0.1, 0.2])
    (run / "progress.csv").write_text("iteration,env_steps,success_rate,episode_reward_mean\n1,100,abc,1\n")
    assert plot([str(tmp_path)]) == 2
    assert (
        f"error: {run / 'progress.csv'}: line 2: success_rate 'abc' is not a number"
        in capsys.readouterr().err
    )
    (run / "progress.csv").write_text("iteration,success_rate\n1,0.5\n")
    with pytest.raises(ResultsError, match="no column env_steps, episode_reward_mean"):
        load_results(tmp_path)


def test_the_same_seed_twice_in_one_arm_is_refused(tmp_path):
    write_run(tmp_path / "ddpg-s0", "none", True, 0, [100], [0.1])
    write_run(tmp_path / "sac-s0", "none", True, 0, [100], [0.2])
    with pytest.raises(ResultsError, match="none/der has seed 0 in more than one run"):
        load_results(tmp_path)


def test_t_quantiles_and_mean_ci():
    assert t_quantile(1) == pytest.approx(12.7062, abs=1e-4) and t_quantile(30) == pytest.approx(
        2.0423, abs=1e-4
    )
    assert t_quantile(31) == pytest.approx(2.0395, abs=2e-4) and t_quantile(10_000) == pytest.approx(
        1.96, abs=1e-3
    )
    mean, half, n = mean_ci(np.array([[1.0, np.nan, np.nan], [3.0, 5.0, np.nan]]))
    assert mean[:2].tolist() == [2.0, 5.0] and math.isnan(mean[2])
    assert half[0] == pytest.approx(12.706204736 * math.sqrt(2) / math.sqrt(2)) and math.isnan(half[1])
    assert n.tolist() == [2, 1, 0]


# ---- any grid: --rows replay.num_shards --lines der.refresh_interval ------------------------------
SHARDS, INTERVAL = "replay.num_shards", "der.refresh_interval"


GRID_ARGS = ["--rows", SHARDS, "--lines", INTERVAL]


# (num_shards, refresh_interval) -> per seed: (env_steps, success_rate); 10 shards and 250 env steps come
# after 2 and 1000 by name (the directories' order), before them by number. (2, 1000) has two seeds.
GRID = {
    (2, 250): [
        ([100, 200, 300, 400], [0.1, 0.5, 0.7, 0.9]),
        ([100, 200, 300], [0.2, 0.4, 0.6]),
        ([150, 300, 450, 600], [0.0, None, 0.55, 0.85]),
    ],
    (2, 1000): [
        ([100, 200, 300, 400, 500], [0.0, 0.2, 0.4, 0.6, 0.8]),
        ([120, 240, 360, 480], [0.1, 0.3, 0.5, 0.7]),
    ],
    (10, 250): [
        ([100, 200, 300], [0.3, 0.6, 0.9]),
        ([110, 220, 330, 440], [0.2, 0.5, 0.8, 0.95]),
        ([90, 180], [0.4, 0.7]),
    ],
    (10, 1000): [
        ([100, 200, 300, 400], [0.1, 0.2, 0.5, 0.9]),
        ([100, 200, 300, 400, 500, 600], [0.0, 0.1, 0.3, 0.6, 0.8, 0.9]),
        ([130, 260, 390], [0.2, 0.45, 0.7]),
    ],
}


def write_grid(root: Path) -> Path:
    for (shards, interval), seeds in GRID.items():
        for seed, (steps, success) in enumerate(seeds):
            write_run(root / f"shards{shards}-every{interval}-s{seed}", "none", True, seed, steps, success,
                      settings={SHARDS: shards, INTERVAL: interval})  # fmt: skip
    return root


def grid_arm(shards: int, interval: int) -> str:
    return f"{SHARDS}={shards}/{INTERVAL}={interval}"


@pytest.fixture(scope="module")
def grid_plotted(tmp_path_factory):
    """One `der plot --rows replay.num_shards --lines der.refresh_interval --smooth 1` of the synthetic
    grid (its table by hand: each iteration's own success rate)."""
    root = write_grid(tmp_path_factory.mktemp("grid"))
    out = root / "plots"
    assert plot([str(root), "--out", str(out), "--points", str(POINTS), *GRID_ARGS, "--smooth", "1"]) == 0
    return root, out, json.loads((out / "results.json").read_text()), (out / "results.md").read_text()


@pytest.mark.parametrize("x_col", ["env_steps", "iteration"])
@pytest.mark.parametrize("metric", ["success_rate", "episode_reward_mean"])
def test_a_grid_of_other_keys_plots_means_and_cis_equal_a_loop_over_the_csv_rows(grid_plotted, x_col, metric):
    root, _, doc, _ = grid_plotted
    assert list(doc["curves"][x_col]) == [grid_arm(*k) for k in ((2, 250), (2, 1000), (10, 250), (10, 1000))]
    for (shards, interval), runs in GRID.items():
        seeds = [csv_rows(d) for d in sorted(root.glob(f"shards{shards}-every{interval}-s*"))]
        assert len(seeds) == len(runs)
        finals = [float(rows[-1][x_col]) for rows in seeds]
        if x_col == "env_steps":
            grid = [statistics.median(finals) * k / (POINTS - 1) for k in range(POINTS)]
        else:
            grid = list(range(1, int(max(finals)) + 1))
        curve = doc["curves"][x_col][grid_arm(shards, interval)][metric]
        assert curve["x"] == pytest.approx(grid)
        expected = [naive_point(seeds, x_col, metric, x) for x in grid]
        assert curve["mean"] == [approx_or_none(m) for m, _, _ in expected]
        assert curve["half_width"] == [approx_or_none(h) for _, h, _ in expected]
        assert curve["n"] == [n for _, _, n in expected]


def test_grid_rows_and_lines_go_by_number_and_are_labelled_key_equals_value(grid_plotted):
    root, out, doc, _ = grid_plotted
    assert sorted(d.name for d in root.iterdir())[0] == "plots"  # then shards10-every1000-s0: by name
    results = load_results(root, SHARDS, INTERVAL)
    assert list(results.arms) == [(2, 250), (2, 1000), (10, 250), (10, 1000)]
    assert results.rows() == [2, 10] and results.lines() == [250, 1000]
    arm = doc["arms"][grid_arm(10, 250)]
    assert (arm[SHARDS], arm[INTERVAL], [r["seed"] for r in arm["runs"]]) == (10, 250, [0, 1, 2])
    svg = (out / "results_env_steps.svg").read_text()
    assert re.findall(r"<!-- (replay\.num_shards=.*?) -->", svg) == [
        f"{SHARDS}=2: {INTERVAL}=250 3 seeds, {INTERVAL}=1000 2 seeds",
        f"{SHARDS}=10: {INTERVAL}=250 3 seeds, {INTERVAL}=1000 3 seeds",
    ]
    assert f"<!-- {INTERVAL}=1000: mean, 95% CI -->" in svg
    assert label(INTERVAL, 1000) == "der.refresh_interval=1000" and label("a.flag", True) == "a.flag=true"
    assert label("der.enabled", False) == "no DER" and label("replay.structure", "none") == "No Human Demos"
    assert ordered("a", {10, 2.5, 1}) == [1, 2.5, 10] and ordered("a", {"10", "9", "b"}) == ["10", "9", "b"]
    assert ordered("a", {True, False}) == [False, True] and ordered("der.enabled", {False, True}) == [
        True,
        False,
    ]
    assert ordered("replay.structure", {"zeta", "one_shot_each", "none"}) == ["none", "one_shot_each", "zeta"]


def test_grid_table_rows_columns_and_ratio_to_the_first_line_by_hand(grid_plotted):
    _, _, doc, md = grid_plotted
    two, ten = doc["table"]
    assert (two[SHARDS], ten[SHARDS]) == (2, 10) and [e[INTERVAL] for e in two["lines"]] == [250, 1000]
    first, second = two["lines"]
    assert first["summary"]["steps_to_0.5"]["values"] == [200, 300, 450]
    assert first["summary"]["steps_to_0.8"]["values"] == [400, 600]
    assert second["summary"]["seeds"] == 2 and second["summary"]["steps_to_0.5"]["values"] == [400, 360]
    assert second["summary"]["steps_to_0.8"]["values"] == [500]
    assert second["summary"]["final_success"]["mean"] == pytest.approx(0.75)
    assert first["ratio_0.5"] is None and first["ratio_0.8"] is None  # the first line is the reference
    ratio = second["ratio_0.5"]
    assert ratio["ratio"] == pytest.approx(380 / (950 / 3)) and ratio["low"] < ratio["ratio"] < ratio["high"]
    assert bootstrap_ratio(np.array([400.0, 360]), np.array([200.0, 300, 450])) == (
        ratio["ratio"], ratio["low"], ratio["high"])  # fmt: skip
    # one seed of 1000 got to 80%: no ratio, but the rank test takes the seed that did not as the slowest
    assert {k: second["ratio_0.8"][k] for k in ("ratio", "low", "high")} == dict.fromkeys(
        ("ratio", "low", "high")
    )
    assert (second["ratio_0.8"]["first"], second["ratio_0.8"]["p"]) == pytest.approx(
        naive_rank([500, math.inf], [400, 600, math.inf]))  # fmt: skip
    assert ten["lines"][1]["ratio_0.5"]["ratio"] == pytest.approx((300 + 400 + 390) / 3 / 200)
    assert ten["lines"][1]["ratio_0.8"]["ratio"] == pytest.approx(450 / 315)
    names = [f"{INTERVAL}=250", f"{INTERVAL}=1000"]
    head = [SHARDS, *(f"final success, {n}" for n in names)]
    for pct in ("50%", "80%"):
        head += [*(f"env steps to {pct}, {n}" for n in names), f"{names[1]} / {names[0]} to {pct}"]
    lines = md.splitlines()
    assert lines[2] == "| " + " | ".join(head) + " |" and lines[3] == "|" + "---|" * 9
    cells = lines[4].strip("| ").split(" | ")
    assert cells[0] == f"{SHARDS}=2" and lines[5].startswith(f"| {SHARDS}=10 | ")
    assert cells[3].endswith("(3/3 reached)") and cells[4].endswith("(2/2 reached)")
    rank = f"first {ratio['first']:.2f}, p={ratio['p']:.2f}"
    assert cells[5] == f"{ratio['ratio']:.2f} [{ratio['low']:.2f}, {ratio['high']:.2f}]; {rank}"
    r80 = second["ratio_0.8"]
    assert cells[7] == "500 (1/2 reached)" and cells[8] == f"—; first {r80['first']:.2f}, p={r80['p']:.2f}"
    assert f"X / {names[0]}: the ratio of line X's mean env steps to those of {names[0]}" in md


def test_the_grid_command_is_recorded_and_makes_the_same_outputs_again(grid_plotted):
    root, out, doc, md = grid_plotted
    command = (f"der plot {root} --out {out} --x both --points {POINTS} --smooth 1 --rows {SHARDS} "
               f"--lines {INTERVAL}")  # fmt: skip
    assert doc["command"] == command and f"`{command}`" in md
    svg = (out / "results_iteration.svg").read_bytes()
    assert plot(shlex.split(command)[2:]) == 0
    assert json.loads((out / "results.json").read_text()) == doc
    assert (out / "results.md").read_text() == md and (out / "results_iteration.svg").read_bytes() == svg


def test_the_default_keys_spelt_out_give_the_same_outputs(plotted, tmp_path):
    root, out, doc, md = plotted
    again = tmp_path / "again"
    argv = [str(root), "--out", str(again), "--points", str(POINTS), "--rows", "replay.structure",
            "--lines", "der.enabled"]  # fmt: skip
    assert plot(argv) == 0
    assert (again / "results.md").read_text() == md.replace(str(out), str(again))
    assert json.loads((again / "results.json").read_text()) == {**doc, "command": doc["command"].replace(
        str(out), str(again))}  # fmt: skip
    for x in ("env_steps", "iteration"):
        assert (again / f"results_{x}.svg").read_bytes() == (out / f"results_{x}.svg").read_bytes()


def test_der_lines_under_other_rows_keep_the_der_no_der_ratio(tmp_path):
    for shards in (10, 2):
        for der in (True, False):
            for seed in (0, 1):
                write_run(tmp_path / f"{shards}-{der}-{seed}", "none", der, seed, [100, 200, 300],
                          [0.1, 0.5 if der else 0.2, 0.6], settings={SHARDS: shards})  # fmt: skip
    table = summary_table(load_results(tmp_path, SHARDS, "der.enabled"), smooth=1)
    assert [row[SHARDS] for row in table] == [2, 10]
    assert set(table[0]) == {SHARDS, "der", "no_der", "ratio_0.5", "ratio_0.8"}
    assert table[0]["ratio_0.5"]["ratio"] == pytest.approx(200 / 300)
    smoothed = summary_table(load_results(tmp_path, SHARDS, "der.enabled"))  # 0.1, 0.3, 0.4: never 50%
    assert smoothed[0]["der"]["steps_to_0.5"]["reached"] == 0
    assert math.isnan(smoothed[0]["ratio_0.5"]["ratio"])
    md = markdown_table(table, SHARDS, "der.enabled", smooth=1)
    assert md.startswith(f"| {SHARDS} | final success, DER | final success, no DER | env steps to 50%, DER |")
    assert f"| {SHARDS}=2 | " in md and "DER / no DER: the ratio" in md


def test_the_same_seed_twice_in_one_grid_arm_is_refused(tmp_path):
    root = write_grid(tmp_path / "grid")  # by shards and DER alone, both intervals' seed 0 fall in one arm
    refused = (
        r"arm replay\.num_shards=10/der has seed 0 in more than one run \(shards10-every1000-s0, shards10-"
    )
    with pytest.raises(ResultsError, match=refused):
        load_results(root, SHARDS, "der.enabled")


def test_a_run_without_a_grid_key_gives_exit_code_2_naming_the_file_and_the_key(tmp_path, capsys):
    root = write_grid(tmp_path / "grid")
    path = root / "shards2-every250-s1" / "config.yaml"
    config = yaml.safe_load(path.read_text())
    del config["der"]["refresh_interval"]
    path.write_text(yaml.safe_dump(config))
    assert plot([str(root), *GRID_ARGS]) == 2
    err = capsys.readouterr().err
    assert err.startswith(f"error: {path}: no der.refresh_interval") and "Traceback" not in err
    assert not (root / "results.json").exists()
    assert plot([str(root), "--rows", "replay", "--lines", SHARDS]) == 2  # a mapping, not a value
    assert "replay {" in (err := capsys.readouterr().err) and "is not a string, bool or number" in err
    assert plot([str(root), "--rows", SHARDS, "--lines", SHARDS]) == 2
    assert "--rows and --lines are both replay.num_shards" in capsys.readouterr().err


@pytest.mark.parametrize("k", [1, 3])
def test_a_grid_table_equals_a_loop_over_the_csv_rows(grid_plotted, k):
    root = grid_plotted[0]
    table = summary_table(load_results(root, SHARDS, INTERVAL), smooth=k)
    for row in table:
        for entry in row["lines"]:
            dirs = sorted(root.glob(f"shards{row[SHARDS]}-every{entry[INTERVAL]}-s*"))
            assert_summary_is_naive(entry["summary"], [csv_rows(d) for d in dirs], k)


# ---- the success window over episodes: episodes_this_iter of unequal sizes ----------------------------
# (structure, der) -> per seed: (env_steps, success_rate, episodes_this_iter). None: an iteration without
# episodes and an empty success_rate; (0.0, 0): the learner's row of an iteration without episodes. A few
# iterations hold few episodes (5, 3, 6), so weighting by episodes differs from the mean of the rates.
EPISODE_RUNS = {
    ("none", True): [
        ([100, 200, 300, 400, 500, 600], [0.0, 0.6, 0.2, 0.7, 0.9, 0.8], [30, 5, 25, 28, 12, 27]),
        ([100, 200, 300, 400, 500], [0.1, None, 0.5, 0.75, 0.85], [20, 0, 30, 24, 26]),
        (list(range(110, 771, 110)), [0.0, 0.3, 0.0, 0.65, 0.8, 0.0, 0.9], [28, 27, 0, 30, 25, 0, 3]),
    ],
    ("none", False): [
        ([120, 240, 360, 480, 600], [0.0, 0.2, 0.45, 0.6, 0.7], [30, 29, 26, 28, 30]),
        ([100, 200, 300, 400, 500, 600], [0.0, 0.1, None, 0.5, 0.55, 0.9], [25, 31, 0, 27, 22, 6]),
        ([130, 260, 390, 520, 650], [0.05, 0.35, 0.6, 0.85, None], [26, 26, 25, 25, 0]),
    ],
}


@pytest.fixture(scope="module")
def episodes_plotted(tmp_path_factory):
    """`der plot --x iteration` (the default window, 3) of runs with an episodes_this_iter column."""
    root = tmp_path_factory.mktemp("episodes")
    for (structure, der), seeds in EPISODE_RUNS.items():
        for seed, (steps, success, episodes) in enumerate(seeds):
            write_run(root / f"{structure}-{'der' if der else 'noder'}-s{seed}", structure, der, seed, steps,
                      success, episodes=episodes)  # fmt: skip
    out = root / "plots"
    assert plot([str(root), "--out", str(out), "--x", "iteration"]) == 0
    return root, out, json.loads((out / "results.json").read_text()), (out / "results.md").read_text()


@pytest.mark.parametrize("k", [1, 2, 3, 4])
def test_the_episode_weighted_table_equals_a_loop_over_the_csv_rows(episodes_plotted, k):
    root, _, doc, _ = episodes_plotted
    table = doc["table"] if k == 3 else summary_table(load_results(root), smooth=k)
    assert doc["smooth"] == 3 and doc["equal_weight_runs"] == []
    for der in (True, False):
        seeds = [csv_rows(d) for d in arm_dirs(root, "none", der)]
        assert_summary_is_naive(table[0]["der" if der else "no_der"], seeds, k)


def test_the_episode_weighted_window_by_hand(episodes_plotted):
    root, out, doc, md = episodes_plotted
    der = doc["table"][0]["der"]
    # seed 0, iteration 2: (0*30 + .6*5) / 35 = .086 (the mean of the rates would be .3); iteration 6:
    # (.7*28 + .9*12 + .8*27) / 67; seed 2's 0-episode rows (0.0) are left out: iteration 7 is
    # (.8*25 + .9*3) / 28, iteration 5 (.65*30 + .8*25) / 55 = .718.
    seeds = {r.seed: r for r in load_results(root).arms[("none", True)]}
    assert smoothed_success(seeds[0])[1] == pytest.approx(3 / 35)
    assert final_success(seeds[0]) == pytest.approx((0.7 * 28 + 0.9 * 12 + 0.8 * 27) / 67)
    assert final_success(seeds[2]) == pytest.approx((0.8 * 25 + 0.9 * 3) / 28)
    assert steps_to(seeds[2], 0.5) == 550  # iteration 4: (.3*27 + .65*30) / 57 = .484
    assert steps_to(seeds[2], 0.8) == 770  # iteration 7: .811 (iteration 5: .718)
    assert steps_to(seeds[2], 0.8, smooth=1) == 550  # its own 0.8 at iteration 5
    assert der["final_success"]["mean"] == pytest.approx(
        statistics.mean([(0.7 * 28 + 0.9 * 12 + 0.8 * 27) / 67, (0.5 * 30 + 0.75 * 24 + 0.85 * 26) / 80,
                         (0.8 * 25 + 0.9 * 3) / 28]))  # fmt: skip
    # no DER seed 2 ends on an iteration without episodes: with --smooth 1 its final is iteration 4's.
    no_der = {r.seed: r for r in load_results(root).arms[("none", False)]}
    assert final_success(no_der[2], smooth=1) == 0.85
    assert "success over the last 3 iterations' episodes, episode-weighted (--smooth 3)" in md
    assert "no episodes_this_iter column" not in md
    command = f"der plot {root} --out {out} --x iteration --points 50 --smooth 3"
    assert doc["command"] == command and f"`{command}`" in md
    assert plot(shlex.split(command)[2:]) == 0  # the recorded command makes the same outputs again
    assert json.loads((out / "results.json").read_text()) == doc and (out / "results.md").read_text() == md


def test_a_single_lucky_iteration_does_not_reach_50_percent_with_a_window_of_3(tmp_path):
    # One iteration at 0.55 between iterations at 0.0 (and one of 5 episodes at 0.6); then a lucky last one.
    success = [0.0, 0.0, 0.55, 0.0, 0.05, 0.6, 0.0, 0.1, 0.0, 0.0, 0.55]
    episodes = [28, 27, 29, 26, 30, 5, 27, 28, 26, 29, 27]
    write_run(tmp_path / "lucky", "none", True, 0, [100 * (i + 1) for i in range(11)], success,
              episodes=episodes)  # fmt: skip
    (run,) = load_results(tmp_path).arms[("none", True)]
    assert steps_to(run, 0.5, smooth=1) == 300 and final_success(run, smooth=1) == 0.55
    assert math.isnan(steps_to(run, 0.5, smooth=3)) and max(smoothed_success(run, 3)) < 0.25
    assert final_success(run, smooth=3) == pytest.approx(0.55 * 27 / (26 + 29 + 27))
    assert smoothed_success(run, 3)[5] == pytest.approx((0.05 * 30 + 0.6 * 5) / 61)  # not (0 + .05 + .6) / 3
    summary = summary_table(load_results(tmp_path))[0]["der"]
    assert summary["steps_to_0.5"]["reached"] == 0 and summary["final_success"]["mean"] < 0.2


def test_a_window_below_1_or_not_an_integer_gives_exit_code_2_naming_smooth(tmp_path, capsys):
    root = write_experiment(tmp_path / "exp")
    for bad in ("0", "-2"):
        assert plot([str(root), "--smooth", bad]) == 2
        err = capsys.readouterr().err
        assert err.startswith("error: --smooth must be an integer >= 1") and f"got {bad}" in err
    assert not (root / "results.json").exists()
    with pytest.raises(SystemExit) as e:
        plot([str(root), "--smooth", "1.5"])
    assert e.value.code == 2 and "argument --smooth: invalid int value: '1.5'" in capsys.readouterr().err
    (run, *_) = load_results(root).arms[("none", True)]
    for bad in (0, 2.0, True):
        with pytest.raises(ValueError, match=r"--smooth\) must be an integer >= 1"):
            smoothed_success(run, bad)
    with pytest.raises(SystemExit):
        plot(["--help"])
    assert "figures' curves stay raw per iteration" in " ".join(capsys.readouterr().out.split())


# ---- the per-run table ------------------------------------------------------------------------------
def write_diagnostic_run(run_dir: Path, der: bool, seed: int, rows: list[tuple], reason: str | None) -> None:
    """A run whose progress.csv has the pool and zone columns: rows of (env_steps, episodes_this_iter,
    success_rate or None, pool_episodes, zone_pool_total, zone_human_total); the sampled shares made up
    from them: human demos none in the first iteration (nothing sampled yet), then 0.01 per iteration
    number; pool demos zone_pool_total / 1000."""
    run_dir.mkdir(parents=True)
    config = {"run_id": run_dir.name, "seed": seed, "env": {"id": ENV}, "replay": {"structure": "none"},
              "der": {"enabled": der}}  # fmt: skip
    (run_dir / "config.yaml").write_text(yaml.safe_dump(config))
    with open(run_dir / "progress.csv", "w", newline="") as f:
        w = csv.writer(f)
        w.writerow(["iteration", "env_steps", "episodes_this_iter", "success_rate", "episode_reward_mean",
                    "pool_episodes", "zone_pool_total", "zone_human_total", "sampled_human_share",
                    "sampled_pool_share"])  # fmt: skip
        for i, (steps, n, rate, pool, zpool, zhuman) in enumerate(rows, 1):
            cell = "" if rate is None else rate
            human, pool_share = ("", "") if i == 1 else (0.01 * i, zpool / 1000)
            w.writerow(
                [i, steps, n, cell, "" if rate is None else -1.0, pool, zpool, zhuman, human, pool_share]
            )
    if reason is not None:
        (run_dir / "summary.json").write_text(json.dumps({"reason": reason, "env_steps": rows[-1][0]}))


def test_the_runs_table_gives_each_seeds_first_success_pool_and_zones_by_hand(tmp_path, capsys):
    root = tmp_path / "exp"
    runs = {
        (True, 0): [
            (100, 10, 0.0, 0, 0, 0),
            (200, 0, None, 0, 0, 0),
            (300, 10, 0.2, 2, 0, 0),
            (400, 10, 0.5, 7, 350, 0),
            (500, 10, 0.9, 16, 800, 0),
        ],
        (True, 1): [(100, 10, 0.0, 0, 0, 0), (200, 10, 0.0, 0, 0, 0)],  # never succeeded: pool empty
        (False, 0): [(100, 10, 0.1, 1, 0, 0), (250, 20, 0.4, 9, 0, 0)],  # no DER: pool fills, zones do not
    }
    reasons = {(True, 0): "success_rate 0.900 over the last 3 iterations >= 0.9", (True, 1): None,
               (False, 0): "env step budget 250 reached"}  # fmt: skip
    for (der, seed), rows in runs.items():
        write_diagnostic_run(
            root / f"{'der' if der else 'noder'}-s{seed}", der, seed, rows, reasons[der, seed]
        )
    # an older run: no pool or zone columns, no episodes_this_iter (its window weighs iterations the same:
    # (0.0 + 0.3) / 2), and a summary.json that cannot be read
    write_run(root / "noder-s1-old", "none", False, 1, [100, 200], [0.0, 0.3])
    (root / "noder-s1-old" / "summary.json").write_text("{not json")
    out = root / "plots"
    assert plot([str(root), "--out", str(out), "--points", "5", "--smooth", "2", "--x", "iteration"]) == 0
    doc = json.loads((out / "results.json").read_text())
    got = {(r["arm"], r["seed"]): r for r in doc["runs"]}
    assert list(got) == [("none/der", 0), ("none/der", 1), ("none/no_der", 0), ("none/no_der", 1)]

    for (der, seed), rows in runs.items():
        r = got["none/der" if der else "none/no_der", seed]
        first = next((steps for steps, n, rate, *_ in rows if rate is not None and rate > 0), None)
        scored = [(n, rate) for _, n, rate, *_ in rows]
        last2 = [(n, rate) for n, rate in scored[-2:] if rate is not None and n > 0]
        final = sum(n * rate for n, rate in last2) / sum(n for n, _ in last2)
        assert r["first_success_env_steps"] == first
        assert r["final_success"] == pytest.approx(final)
        assert (r["env_steps"], r["iterations"]) == (rows[-1][0], len(rows))
        assert (r["pool_episodes"], r["zone_pool_transitions"], r["zone_human_transitions"]) == rows[-1][3:]
        assert r["stop"] == reasons[der, seed]
        humans = [0.01 * i for i in range(2, len(rows) + 1)]
        assert r["sampled_human_share"] == pytest.approx(sum(humans) / len(humans))
        pools = [zpool / 1000 for _, _, _, _, zpool, _ in rows[1:] if zpool > 0]
        assert r["sampled_pool_share"] == (pytest.approx(sum(pools) / len(pools)) if pools else None)
    old = got["none/no_der", 1]
    assert old["stop"] == "(summary.json not readable)"
    assert old["pool_episodes"] is None and old["first_success_env_steps"] == 200  # older columns: null
    md = (out / "results.md").read_text()
    runs_md = md[md.index("## Runs") :]
    assert (
        "| none/der | 1 | (running: no summary.json) | 200 | — | 0.00 | 0 | 0 | 0 | — | 2.0% | — |" in runs_md
    )
    assert "| 500 | 300 | 0.70 | 16 | 800 | 0 | — | 3.5% | 57.5% |" in runs_md  # DER seed 0: (0.35 + 0.8) / 2
    assert "| none/der | 0 | success_rate 0.900 over the last 3 iterations >= 0.9 | 500 | 300 |" in runs_md
    assert (
        "| none/no_der | 1 | (summary.json not readable) | 200 | 200 | 0.15 | — | — | — | — | — | — |"
        in runs_md
    )
    # the run without a summary.json (DER seed 1) is named as not finished, in results.md and on stderr;
    # the one whose summary.json cannot be read has finished and is not
    note = "Not finished: 1 run(s) have no summary.json yet (der-s1)."
    assert note in md[: md.index("## Runs")]
    assert f"warning: {note}" in capsys.readouterr().err


def test_the_runs_table_says_when_the_zones_lost_the_last_of_their_human_demos(tmp_path):
    root = tmp_path / "exp"
    rows = {  # (env_steps, episodes, success, pool_episodes, zone_pool_total, zone_human_total)
        (True, 0): [(100, 10, 0.0, 0, 0, 600), (200, 10, 0.1, 1, 200, 400), (300, 10, 0.1, 2, 600, 0),
                    (400, 10, 0.2, 3, 600, 0)],
        (True, 1): [(100, 10, 0.0, 0, 0, 0), (200, 10, 0.0, 0, 0, 0)],  # never held any: never "gone"
        (False, 0): [(100, 10, 0.0, 0, 0, 600), (200, 10, 0.3, 2, 0, 600)],  # DER off keeps them
    }  # fmt: skip
    for (der, seed), r in rows.items():
        write_diagnostic_run(root / f"{'der' if der else 'noder'}-s{seed}", der, seed, r, None)
    assert plot([str(root), "--out", str(root / "plots"), "--x", "iteration"]) == 0
    doc = json.loads((root / "plots" / "results.json").read_text())
    gone = {(r["arm"], r["seed"]): r["human_demos_gone_env_steps"] for r in doc["runs"]}
    assert gone == {("none/der", 0): 300, ("none/der", 1): None, ("none/no_der", 0): None}
    assert "| 600 | 0 | 300 |" in (root / "plots" / "results.md").read_text()


def test_a_seed_that_stopped_at_its_target_holds_its_last_value_to_the_end_of_its_arms_curve(tmp_path):
    # none/der: seed 0 stopped at its success target at 300 env steps, seed 1 ran to its budget (900),
    # seed 2 stopped at 500 with an unreadable summary.json (so it does not count as at its target).
    # none/no_der: both seeds stopped at the target, at 200 and 300 env steps.
    root = tmp_path / "exp"
    seeds = [
        ([100, 200, 300], [0.2, 0.6, 0.95]),
        ([150, 300, 450, 600, 750, 900], [0.0, 0.1, 0.2, 0.3, 0.4, 0.5]),
        ([100, 300, 500], [0.1, 0.3, 0.4]),
    ]
    for seed, (steps, success) in enumerate(seeds):
        write_run(root / f"none-der-s{seed}", "none", True, seed, steps, success)
    (root / "none-der-s0" / "summary.json").write_text(
        json.dumps({"reason": "success_rate 0.950 over the last 3 iterations >= 0.9"})
    )
    (root / "none-der-s1" / "summary.json").write_text(json.dumps({"reason": "env step budget 900 reached"}))
    (root / "none-der-s2" / "summary.json").write_text("{not json")
    for seed, (steps, success) in enumerate([([100, 200], [0.5, 0.95]), ([100, 200, 300], [0.3, 0.9, 0.92])]):
        write_run(root / f"none-noder-s{seed}", "none", False, seed, steps, success)
        (root / f"none-noder-s{seed}" / "summary.json").write_text(
            json.dumps({"reason": f"success_rate {success[-1]:.3f} over the last 3 iterations >= 0.9"})
        )
    out = root / "plots"
    assert plot([str(root), "--out", str(out), "--points", "7"]) == 0
    doc = json.loads((out / "results.json").read_text())
    curve = doc["curves"]["env_steps"]["none/der"]["success_rate"]
    # Extents: seed 0 counts as the arm's longest (900), seeds 1 and 2 as their own: median(900, 900, 500).
    assert curve["x"] == pytest.approx([150.0 * k for k in range(7)])
    # By hand: at 600 seed 0 holds 0.95, seed 1 is at 0.3, seed 2 has ended (500): two seeds.
    assert curve["n"][4] == 2 and curve["mean"][4] == pytest.approx((0.95 + 0.3) / 2)
    assert curve["n"][6] == 2 and curve["mean"][6] == pytest.approx((0.95 + 0.5) / 2)
    assert curve["n"][3] == 3 and curve["mean"][3] == pytest.approx((0.95 + 0.2 + 0.3) / 3)  # at 450
    # Iterations: seed 0's 3 hold to iteration 6 too; seed 2 ends at 3.
    it = doc["curves"]["iteration"]["none/der"]["success_rate"]
    assert it["x"] == [1, 2, 3, 4, 5, 6] and it["n"] == [3, 3, 3, 2, 2, 2]
    assert it["mean"][5] == pytest.approx((0.95 + 0.5) / 2)
    reward = doc["curves"]["iteration"]["none/der"]["episode_reward_mean"]
    assert reward["n"][5] == 2  # the reward is held the same way
    # An arm whose seeds all stopped at the target ends where the last of them stopped (300), not where
    # the other arm's curve ends (900): no value is drawn past where any seed of the arm was measured.
    done = doc["curves"]["env_steps"]["none/no_der"]["success_rate"]
    assert done["x"] == pytest.approx([50.0 * k for k in range(7)])
    assert done["n"][-1] == 2 and done["mean"][-1] == pytest.approx((0.95 + 0.92) / 2)
    assert doc["curves"]["iteration"]["none/no_der"]["success_rate"]["x"] == [1, 2, 3]
