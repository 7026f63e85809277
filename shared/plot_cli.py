"""`der plot RESULTS_DIR`: the paper's Fig. 3/4 and a table of an experiment's runs (shared/results.py)."""

from __future__ import annotations

import argparse
import json
import shlex
import sys
from pathlib import Path
from typing import Any

from shared.results import (
    X_AXES,
    ResultsError,
    curves,
    load_results,
    markdown_table,
    plot_figure,
    results_document,
    summary_table,
)


def plot_command(args: argparse.Namespace) -> str:
    """The command line that makes these outputs again, every option spelt out."""
    words = ["der", "plot", args.results_dir]
    if args.out:
        words += ["--out", args.out]
    return shlex.join([*words, "--x", args.x, "--points", str(args.points)])


def write_plots(results_dir: Path, out: Path, x_axes: list[str], points: int,
                command: str) -> tuple[list[Path], str]:  # fmt: skip
    """Figures, results.md and results.json of a results directory under `out`; the paths and the table."""
    results = load_results(results_dir)
    curves_by_x = {x: curves(results, x, points) for x in x_axes}
    table = summary_table(results)
    paths: list[Path] = []
    for x, arm_curves in curves_by_x.items():
        paths += plot_figure(results, arm_curves, x, out / f"results_{x}")
    text = markdown_table(table)
    figures = "\n".join(f"![{p.stem}]({p.name})" for p in paths if p.suffix == ".png")
    skipped = "".join(f"\nSkipped {name}: {why}." for name, why in results.skipped)
    md = (f"# Results: {results.env_id}\n\n{text}\n{skipped}\n\n{figures}\n\n"
          f"Made with `{command}` (in {Path.cwd()}).\n")  # fmt: skip
    paths.append(out / "results.md")
    paths[-1].write_text(md)
    paths.append(out / "results.json")
    doc = results_document(results, curves_by_x, table, command)
    paths[-1].write_text(json.dumps(doc, indent=1) + "\n")
    return paths, text


def cmd_plot(args: argparse.Namespace) -> int:
    if args.points < 2:
        print(f"error: --points must be >= 2, got {args.points}", file=sys.stderr)
        return 2
    out = Path(args.out or args.results_dir)
    x_axes = list(X_AXES) if args.x == "both" else [args.x]
    try:
        paths, table = write_plots(Path(args.results_dir), out, x_axes, args.points, plot_command(args))
    except ResultsError as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    except OSError as e:  # the output directory not writable, the disk full
        print(f"error: writing under {out}: {e}", file=sys.stderr)
        return 2
    print(table)
    print()
    for p in paths:
        print(f"wrote {p}")
    return 0


def add_plot_command(sub: Any) -> None:
    p = sub.add_parser(
        "plot",
        help="success-rate and reward curves (DER vs no DER, per replay structure) and a table of a "
        "results directory",
        description="Read a results directory (der experiment's index.json, or else every sub-directory "
        "with progress.csv and config.yaml; one env id), group its runs into arms (replay.structure, "
        "der.enabled) whose runs are the seeds, and write results_<x>.png/.svg (success rate left, mean "
        "episode reward right, one row per structure; seeds' mean with a 95% Student-t band), "
        "results.md (final success rate, env steps to 50% and 80% success, DER / no DER ratio with a "
        "bootstrap interval, the command) and results.json (every plotted array). Partial runs count as "
        "far as they got.",
    )
    p.add_argument("results_dir", metavar="RESULTS_DIR", help="directory of run directories (der experiment)")
    p.add_argument("--out", metavar="DIR", help="where to write the outputs (default: RESULTS_DIR)")
    p.add_argument("--x", choices=(*X_AXES, "both"), default="both",
                   help="x axis: env steps, iteration, or a figure of each (default both)")  # fmt: skip
    p.add_argument("--points", type=int, default=50,
                   help="points of the env-steps grid, 0 to each arm's median final env steps")  # fmt: skip
    p.set_defaults(func=cmd_plot)
