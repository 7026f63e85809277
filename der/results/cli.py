"""`der plot RESULTS_DIR`: the paper's Fig. 3/4, or any grid's figure, and a table of an experiment's runs
(der/results/load.py)."""

from __future__ import annotations

import argparse
import json
import shlex
import sys
import textwrap
from pathlib import Path
from typing import Any

from der.results.factors import factor_markdown, factor_table, plot_factors
from der.results.load import (
    DEFAULT_LINES,
    DEFAULT_ROWS,
    DEFAULT_SMOOTH,
    X_AXES,
    Results,
    ResultsError,
    curves,
    load_results,
)
from der.results.plot import plot_figure
from der.results.runs import runs_markdown, runs_table
from der.results.table import equal_weight_runs, markdown_table, results_document, summary_table


def plot_command(args: argparse.Namespace) -> str:
    """The command line that makes these outputs again, every option spelt out, --smooth included (--rows
    and --lines only where not the paper's keys)."""
    words = ["der", "plot", args.results_dir]
    if args.out:
        words += ["--out", args.out]
    words += ["--x", args.x, "--points", str(args.points), "--smooth", str(args.smooth)]
    if args.rows != DEFAULT_ROWS:
        words += ["--rows", args.rows]
    if args.lines != DEFAULT_LINES:
        words += ["--lines", args.lines]
    if args.one_factor:
        words += ["--one-factor"]
    return shlex.join(words)


def write_plots(results_dir: Path, out: Path, x_axes: list[str], points: int, command: str,
                rows: str = DEFAULT_ROWS, lines: str = DEFAULT_LINES, smooth: int = DEFAULT_SMOOTH,
                one_factor: bool = False) -> tuple[list[Path], str, list[str]]:  # fmt: skip
    """Figures, results.md and results.json of a results directory under `out`, a figure row per value of
    config key `rows` and a line per value of `lines` (raw per-iteration curves), the table's success
    over each seed's last `smooth` iterations' episodes; with `one_factor`, also each key's effect at the
    other's default (der/results/factors.py); the paths, the table and the runs not finished."""
    results = load_results(results_dir, rows, lines)
    curves_by_x = {x: curves(results, x, points) for x in x_axes}
    table = summary_table(results, smooth)
    factors = factor_table(results, smooth) if one_factor else None
    paths: list[Path] = []
    if factors is not None:
        paths += plot_factors(results, factors, out / "results_factors")
    for x, arm_curves in curves_by_x.items():
        paths += plot_figure(results, arm_curves, x, out / f"results_{x}")
    text = markdown_table(table, rows, lines, smooth)
    if factors is not None:
        text = f"{factor_markdown(factors, smooth)}\n\nEvery setting:\n\n{text}"
    figures = "\n".join(f"![{p.stem}]({p.name})" for p in paths if p.suffix == ".png")
    skipped = "".join(f"\nSkipped {name}: {why}." for name, why in results.skipped)
    if smooth > 1 and (equal := equal_weight_runs(results)):
        skipped += (f"\n{len(equal)} of the runs have no episodes_this_iter column (older runs): each of "
                    "their iterations weighs the same in the success window (results.json: "
                    "equal_weight_runs).")  # fmt: skip
    if unfinished := unfinished_runs(results):
        skipped += f"\n{unfinished_note(unfinished)}"
    per_run = runs_table(results, smooth)
    md = (f"# Results: {results.env_id}\n\n{text}\n{skipped}\n\n{figures}\n\n"
          f"## Runs\n\n{runs_markdown(per_run, smooth)}\n\n"
          f"Made with `{command}` (in {Path.cwd()}).\n")  # fmt: skip
    paths.append(out / "results.md")
    paths[-1].write_text(md)
    paths.append(out / "results.json")
    doc = results_document(results, curves_by_x, table, command, smooth, per_run, factors)
    paths[-1].write_text(json.dumps(doc, indent=1) + "\n")
    return paths, text, unfinished


def unfinished_runs(results: Results) -> list[str]:
    """The names of the plotted runs without a summary.json (running, or stopped before writing one)."""
    return [r.name for seeds in results.arms.values() for r in seeds if r.stop is None]


def unfinished_note(names: list[str]) -> str:
    """What results.md and der plot's stderr say of runs that have not finished: they count as they stand."""
    return (f"Not finished: {len(names)} run(s) have no summary.json yet ({', '.join(names)}). They are "
            "plotted and counted as they stand: their curves end at their last iteration so far, and one "
            "that has not reached a success level counts as not reaching it.")  # fmt: skip


def cmd_plot(args: argparse.Namespace) -> int:
    if args.points < 2:
        print(f"error: --points must be >= 2, got {args.points}", file=sys.stderr)
        return 2
    if args.rows == args.lines:
        print(f"error: --rows and --lines are both {args.rows}: give two different keys", file=sys.stderr)
        return 2
    if args.smooth < 1:
        print(f"error: --smooth must be an integer >= 1 (iterations), got {args.smooth}", file=sys.stderr)
        return 2
    out = Path(args.out or args.results_dir)
    x_axes = list(X_AXES) if args.x == "both" else [args.x]
    try:
        paths, table, unfinished = write_plots(
            Path(args.results_dir), out, x_axes, args.points, plot_command(args), args.rows, args.lines,
            args.smooth, args.one_factor,
        )  # fmt: skip
    except ResultsError as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    except OSError as e:  # the output directory not writable, the disk full
        print(f"error: writing under {out}: {e}", file=sys.stderr)
        return 2
    print(table)
    print()
    if unfinished:
        print(f"warning: {unfinished_note(unfinished)}", file=sys.stderr)
    for p in paths:
        print(f"wrote {p}")
    return 0


DESCRIPTION = (
    "Read a results directory (der experiment's index.json, or else every sub-directory with progress.csv "
    "and config.yaml; one env id), group its runs into arms by two keys of their config.yaml (--rows and "
    "--lines; by default replay.structure and der.enabled, the paper's Fig. 3/4) whose runs are the seeds, "
    "and write results_<x>.png/.svg (success rate left, mean episode reward right, one row per value of "
    "--rows, one line per value of --lines; seeds' mean with a 95% Student-t band of the raw per-iteration "
    "values), results.md (final success rate, env steps to 50% and 80% success, and their ratio with a "
    "bootstrap interval and a rank test of all the seeds: DER / no DER, or each line value's against the "
    "first's; a seed's success there is "
    "over its last --smooth iterations' episodes; the command) and results.json (every plotted array). "
    "Partial runs count as far as they got: runs without a summary.json yet are named in results.md and "
    "warned of on stderr."
)
EPILOG = """\
--rows and --lines take any dotted config key whose values are strings, bools or numbers (numbers are
ordered ascending, replay structures in the paper's order, DER first); every run's config.yaml must
have both.

--smooth K: an iteration holds a few dozen episodes, so one iteration's success rate is noisy. The
table's success of a seed at iteration i is over the episodes of its iterations i-K+1..i,
episode-weighted (sum of success_rate * episodes_this_iter over sum of episodes_this_iter; iterations
without episodes left out; the first K-1 iterations over those so far; runs without an
episodes_this_iter column weigh iterations equally). Final success is that at a seed's last iteration,
env steps to X% those of its first iteration at >= X. K=1: each iteration alone. The figures' curves
are always the raw per-iteration values.

A seed that stopped at its success target (summary.json's reason) keeps its last value to the end of
its arm's curve, the furthest x any seed of that arm got to: it is done, not missing, and without it the
mean past its end would be over the seeds still learning only. An arm whose seeds all stopped at the
target ends where the last of them stopped, short of arms that ran on, so a curve is never drawn where
no seed of its arm was measured. Seeds that stopped for any other reason end where they stopped.

A study grid of refresh intervals (lines) by shard counts (rows), one key varied at a time:
  der plot runs/experiments/peg-in-hole-study --rows replay.num_shards --lines der.refresh_interval \\
      --one-factor"""


def add_plot_command(sub: Any) -> None:
    p = sub.add_parser(
        "plot",
        help="success-rate and reward curves (DER vs no DER per replay structure, or any two config keys) "
        "and a table of a results directory",
        description=textwrap.fill(DESCRIPTION, 104),
        epilog=EPILOG,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    p.add_argument("results_dir", metavar="RESULTS_DIR", help="directory of run directories (der experiment)")
    p.add_argument("--out", metavar="DIR", help="where to write the outputs (default: RESULTS_DIR)")
    p.add_argument("--x", choices=(*X_AXES, "both"), default="both",
                   help="x axis: env steps, iteration, or a figure of each (default both)")  # fmt: skip
    p.add_argument("--points", type=int, default=50,
                   help="points of the env-steps grid, 0 to the median of each arm's final env steps (a "
                   "seed at its success target counting as the arm's longest)")  # fmt: skip
    p.add_argument("--rows", metavar="KEY", default=DEFAULT_ROWS,
                   help=f"config key with a figure row per value (default {DEFAULT_ROWS})")  # fmt: skip
    p.add_argument("--lines", metavar="KEY", default=DEFAULT_LINES,
                   help=f"config key with a line per value (default {DEFAULT_LINES})")  # fmt: skip
    p.add_argument("--smooth", metavar="K", type=int, default=DEFAULT_SMOOTH,
                   help="the table's success window: over each seed's last K iterations' episodes, "
                   f"episode-weighted (default {DEFAULT_SMOOTH}; 1: each iteration's own rate); the "
                   "figures' curves stay raw per iteration")  # fmt: skip
    p.add_argument("--one-factor", action="store_true",
                   help="the grid varies --rows and --lines one at a time around a default setting (the "
                   "value most runs have): also table and draw each key's effect at the other's default, "
                   "against the default (results_factors.png/.svg; its env-steps panels end a quarter "
                   "above the highest seed, and an interval cut there has its end written at the "
                   "top)")  # fmt: skip
    p.set_defaults(func=cmd_plot)
