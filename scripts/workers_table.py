"""Issue 33's table from `der run` directories: per run, the workers and their pace, the env steps of the
first iteration at or above a success rate, the largest |mean Q| against the range the rewards allow,
and the learner's median updates/s and replay ratio (trained samples per env step).

    python scripts/workers_table.py RUN_DIR [RUN_DIR ...] [--success 0.8]

Each RUN_DIR is a run directory (its config.yaml, progress.csv and summary.json) or a folder of them.
Prints a Markdown table (docs/experiments.md, "More workers, worse learning").
"""

from __future__ import annotations

import argparse
import csv
import json
import math
import statistics
import sys
from pathlib import Path

import yaml

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))


def _num(cell: str) -> float | None:
    """A cell's number; None where it is empty or NaN (no update had been read yet)."""
    try:
        value = float(cell)
    except ValueError:
        return None
    return None if math.isnan(value) else value


def run_row(run_dir: Path, threshold: float) -> list[str]:
    cfg = yaml.safe_load((run_dir / "config.yaml").read_text())
    rows = list(csv.DictReader((run_dir / "progress.csv").read_text().splitlines()))
    summary = json.loads((run_dir / "summary.json").read_text())
    first = next((int(r["env_steps"]) for r in rows if float(r["success_rate"]) >= threshold), None)
    qs = [abs(q) for r in rows if (q := _num(r["mean_q"])) is not None]
    bounds = [b for r in rows if (b := _num(r.get("q_bound", ""))) is not None]
    trained = [r for r in rows if float(r["updates_per_s"]) > 0]
    ups = statistics.median(float(r["updates_per_s"]) for r in trained) if trained else 0.0
    ratio = [v for r in trained if (v := _num(r["replay_ratio"])) is not None]
    a = cfg["actor"]
    return [
        f"{a['workers']} x {a['max_steps_per_s']:g}", str(cfg["seed"]),
        f"{first:,}" if first is not None else f"not by {int(rows[-1]['env_steps']):,}",
        f"{max(qs):.1f}" if qs else "-", f"{max(bounds):.1f}" if bounds else "-",
        f"{ups:.0f}", f"{statistics.median(ratio):.0f}" if ratio else "-",
        f"{summary['reason']} at {int(summary['env_steps']):,}",
    ]  # fmt: skip


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0], epilog=__doc__,
                                 formatter_class=argparse.RawDescriptionHelpFormatter)  # fmt: skip
    ap.add_argument("dirs", nargs="+", type=Path)
    ap.add_argument("--success", type=float, default=0.8, help="the success rate whose env steps are shown")
    args = ap.parse_args()
    runs = sorted({p.parent for d in args.dirs for p in d.glob("**/summary.json")})
    head = ["workers x steps/s", "seed", f"env steps to {args.success:g}", "largest mean Q", "q_bound",
            "updates/s", "replay ratio", "stopped, at env steps"]  # fmt: skip
    print("| " + " | ".join(head) + " |")
    print("|" + "---|" * len(head))
    for r in sorted((run_row(d, args.success) for d in runs), key=lambda r: (int(r[0].split()[0]), r[1])):
        print("| " + " | ".join(r) + " |")


if __name__ == "__main__":
    main()
