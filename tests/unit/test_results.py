"""`der plot`: curves, table and figures of synthetic run directories, against a naive loop over the CSVs."""

from __future__ import annotations

import argparse
import csv
import json
import math
import statistics
from pathlib import Path

import numpy as np
import pytest
import yaml

from shared.plot_cli import add_plot_command
from shared.results import (
    ResultsError,
    bootstrap_ratio,
    load_results,
    mean_ci,
    summary_table,
    t_quantile,
)

pytestmark = pytest.mark.unit

ENV = "PointInsertion-v0"
POINTS = 7
EXTRA = ("time_s", "episodes", "learner_updates", "samples_trained", "replay_ratio")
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


def write_run(run_dir: Path, structure: str, der: bool, seed: int, steps: list[int],
              success: list[float | None], env_id: str = ENV) -> Path:  # fmt: skip
    run_dir.mkdir(parents=True)
    config = {"run_id": run_dir.name, "seed": seed, "env": {"id": env_id},
              "replay": {"structure": structure}, "der": {"enabled": der}}  # fmt: skip
    (run_dir / "config.yaml").write_text(yaml.safe_dump(config))
    with open(run_dir / "progress.csv", "w", newline="") as f:
        w = csv.writer(f)
        w.writerow(["iteration", *EXTRA[:1], "env_steps", "success_rate", "episode_reward_mean", *EXTRA[1:]])
        for i, (s, p) in enumerate(zip(steps, success, strict=True), 1):
            reward = "" if p is None else round(100 * p - 20 + 3 * seed + 0.7 * i, 4)
            w.writerow([i, 5.0 * i, s, "" if p is None else p, reward, i * 10, i * 50, i * 512, ""])
    return run_dir


def write_experiment(root: Path) -> Path:
    for (structure, der), seeds in RUNS.items():
        for seed, (steps, success) in enumerate(seeds):
            name = f"{structure}-{'der' if der else 'noder'}-s{seed}"
            write_run(root / name, structure, der, seed, steps, success)
    return root


def plot(argv: list[str]) -> int:
    parser = argparse.ArgumentParser(prog="der")
    add_plot_command(parser.add_subparsers())
    args = parser.parse_args(["plot", *argv])
    return args.func(args)


@pytest.fixture(scope="module")
def plotted(tmp_path_factory):
    """One `der plot` of the synthetic experiment: its directory, results.json, results.md and stdout."""
    root = write_experiment(tmp_path_factory.mktemp("experiment"))
    out = root / "plots"
    assert plot([str(root), "--out", str(out), "--points", str(POINTS)]) == 0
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


def test_steps_to_50_and_80_percent_by_hand(plotted):
    _, _, doc, md = plotted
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


def test_the_bootstrap_ratio_is_deterministic_and_brackets_the_point_ratio(plotted):
    root, _, doc, md = plotted
    ratio = doc["table"][0]["ratio_0.5"]  # none: DER 380 mean env steps, no DER 650
    assert doc["table"][0]["structure"] == "none"
    assert ratio["ratio"] == pytest.approx(380 / 650)
    assert ratio["low"] < ratio["ratio"] < ratio["high"]
    again = summary_table(load_results(root))[0]["ratio_0.5"]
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
    command = f"der plot {root} --out {out} --x both --points {POINTS}"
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
