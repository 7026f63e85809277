"""Run directories written by hand for `der plot`'s tests, the command called in-process, and the rank
test by hand.
"""

from __future__ import annotations

import argparse
import csv
import itertools
from pathlib import Path

import yaml

from der.results.cli import add_plot_command

EXTRA = ("time_s", "episodes", "learner_updates", "samples_trained", "replay_ratio")  # progress.csv columns

ENV = "PointInsertion-v0"


def write_run(run_dir: Path, structure: str, der: bool, seed: int, steps: list[int],
              success: list[float | None], env_id: str = ENV, settings: dict | None = None,
              episodes: list[int] | None = None) -> Path:  # fmt: skip
    """A run directory; `settings`: more config keys, dotted (replay.num_shards: 2); `episodes`: an
    episodes_this_iter column (without it, as older runs: no such column)."""
    run_dir.mkdir(parents=True)
    config = {"run_id": run_dir.name, "seed": seed, "env": {"id": env_id},
              "replay": {"structure": structure}, "der": {"enabled": der}}  # fmt: skip
    for key, value in (settings or {}).items():
        *parents, leaf = key.split(".")
        node = config
        for part in parents:
            node = node.setdefault(part, {})
        node[leaf] = value
    (run_dir / "config.yaml").write_text(yaml.safe_dump(config))
    with open(run_dir / "progress.csv", "w", newline="") as f:
        w = csv.writer(f)
        per_iter = ["episodes_this_iter"] if episodes is not None else []
        w.writerow(["iteration", *EXTRA[:1], "env_steps", *per_iter, "success_rate", "episode_reward_mean",
                    *EXTRA[1:]])  # fmt: skip
        for i, (s, p) in enumerate(zip(steps, success, strict=True), 1):
            reward = "" if p is None else round(100 * p - 20 + 3 * seed + 0.7 * i, 4)
            ep = [episodes[i - 1]] if episodes is not None else []
            w.writerow([i, 5.0 * i, s, *ep, "" if p is None else p, reward, i * 10, i * 50, i * 512, ""])
    return run_dir


def plot(argv: list[str]) -> int:
    parser = argparse.ArgumentParser(prog="der")
    add_plot_command(parser.add_subparsers())
    args = parser.parse_args(["plot", *argv])
    return args.func(args)


def naive_rank(a: list[float], b: list[float]) -> tuple[float, float]:
    """The rank test by hand: the share of (a, b) pairs where a is smaller (ties half), and the fraction of
    all splits of the pooled values into groups of a's and b's sizes whose share is as far from 1/2."""

    def share(x: list[float], y: list[float]) -> float:
        return sum(1.0 if u < v else 0.5 if u == v else 0.0 for u in x for v in y) / (len(x) * len(y))

    pooled, observed = [*a, *b], share(a, b)
    splits = list(itertools.combinations(range(len(pooled)), len(a)))
    far = 0
    for idx in splits:
        x = [pooled[i] for i in idx]
        y = [pooled[i] for i in range(len(pooled)) if i not in idx]
        far += abs(share(x, y) - 0.5) >= abs(observed - 0.5) - 1e-12
    return observed, far / len(splits)
