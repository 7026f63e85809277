"""The test of docs/results/many-workers/PROTOCOL.md: do 30 workers reach 0.8 success within twice the env
steps that 2 workers need?

    python scripts/workers_claim.py runs/experiments/many-workers [--eval]
        [--plot docs/images/workers-claim.png] [--json docs/results/many-workers/claim.json]

Reads every run directory of the results folder (config.yaml, summary.json): its arm (actor.workers), its
seed and its env steps to the stop rule; a run stopped by anything else is censored at the env-step
budget. With --eval it also plays each run's final policy greedily on the protocol's 20 env seeds
(`der eval`, kept in the run directory as eval.json). Prints the per-run table and the figures; the
statistics are scipy's and lifelines', the arithmetic in `claim` is all there is here.
"""

from __future__ import annotations

import argparse
import json
import math
import subprocess
import sys
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import yaml

ROOT = Path(__file__).resolve().parents[1]
FACTOR = 2.0  # the claim: within twice the env steps
EVAL_EPISODES, EVAL_SEED = 20, 1000  # the protocol's greedy check


@dataclass
class Run:
    name: str
    workers: int
    seed: int
    steps: float  # env steps to the stop rule, or the budget when censored
    reached: bool
    reason: str
    greedy: float | None = None  # the final policy's greedy success on the protocol's seeds


def read_run(run_dir: Path) -> Run:
    cfg = yaml.safe_load((run_dir / "config.yaml").read_text())
    summary = json.loads((run_dir / "summary.json").read_text())
    reason = str(summary.get("reason", ""))
    reached = reason.startswith("success_rate")
    budget = cfg["stop"]["env_steps"]
    steps = float(summary["env_steps"]) if reached else float(budget)
    greedy = None
    if (run_dir / "eval.json").is_file():
        greedy = json.loads((run_dir / "eval.json").read_text())["success_rate"]
    return Run(run_dir.name, int(cfg["actor"]["workers"]), int(cfg["seed"]), steps, reached, reason, greedy)


def evaluate(run_dir: Path) -> None:
    """The final policy, greedy, on the protocol's env seeds: RUN_DIR/eval.json (kept once made)."""
    out = run_dir / "eval.json"
    if out.is_file():
        return
    der = Path(sys.executable).parent / "der"
    subprocess.run(
        [str(der), "eval", str(run_dir / "checkpoints" / "final.pt"), "--episodes", str(EVAL_EPISODES),
         "--seed", str(EVAL_SEED), "--json", str(out)],
        check=True, stdout=subprocess.DEVNULL, stdin=subprocess.DEVNULL,
    )  # fmt: skip


def claim(few: list[Run], many: list[Run], factor: float = FACTOR, seed: int = 0) -> dict:
    """The protocol's test of `many` against `factor` x `few` (env steps to the threshold, censored runs
    slower than any that got there):
    - Mann-Whitney U, one-sided ("less"), of many's steps against factor x few's, censored as +inf;
    - the ratio of median steps (many / few) with its 95% percentile-bootstrap interval, each arm
      resampled on its own (inf where a resampled median is censored);
    - Kaplan-Meier medians of both arms and the log-rank test (lifelines), censored at the budget."""
    from lifelines import KaplanMeierFitter
    from lifelines.statistics import logrank_test
    from scipy import stats

    def ranked(runs: list[Run], scale: float = 1.0) -> np.ndarray:
        return np.array([r.steps * scale if r.reached else math.inf for r in runs])

    a, b = ranked(many), ranked(few, factor)
    u = stats.mannwhitneyu(a, b, alternative="less", method="auto")
    ratio = lambda x, y, axis=-1: np.median(x, axis=axis) / np.median(y, axis=axis)  # noqa: E731
    ra, rb = ranked(many), ranked(few)
    with np.errstate(invalid="ignore"):  # inf / inf of resamples of censored runs: NaN, not a warning
        boot = stats.bootstrap((ra, rb), ratio, vectorized=True, paired=False, n_resamples=10_000,
                               confidence_level=0.95, method="percentile", random_state=seed)  # fmt: skip
    km = {}
    for name, runs in (("few", few), ("many", many)):
        kmf = KaplanMeierFitter().fit([r.steps for r in runs], [r.reached for r in runs], label=name)
        km[name] = float(kmf.median_survival_time_)
    lr = logrank_test([r.steps for r in many], [r.steps for r in few], [r.reached for r in many],
                      [r.reached for r in few])  # fmt: skip
    return {
        "factor": factor,
        "seeds": {"few": len(few), "many": len(many)},
        "reached": {"few": sum(r.reached for r in few), "many": sum(r.reached for r in many)},
        "median_steps": {"few": float(np.median(rb)), "many": float(np.median(ra))},
        "max_steps": {"few": float(np.max(rb)), "many": float(np.max(ra))},  # inf: a run censored
        "median_ratio": float(ratio(ra, rb)),
        "median_ratio_ci95": [float(boot.confidence_interval.low), float(boot.confidence_interval.high)],
        "mann_whitney_u": float(u.statistic),
        "p_within_factor": float(u.pvalue),  # H1: many's steps < factor x few's
        "km_median_steps": km,
        "logrank_p": float(lr.p_value),
        "runs_within_factor_of_few_median": int(
            sum(r.reached and r.steps <= factor * np.median(rb) for r in many)
        ),  # fmt: skip
        "holds": bool(u.pvalue < 0.05),
    }


def plot(few: list[Run], many: list[Run], labels: tuple[str, str], out: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    from lifelines import KaplanMeierFitter

    fig, ax = plt.subplots(figsize=(7, 4))
    for runs, label in zip((few, many), labels, strict=True):
        kmf = KaplanMeierFitter().fit([r.steps for r in runs], [r.reached for r in runs], label=label)
        frac = 1.0 - kmf.survival_function_[label]
        ax.step(
            frac.index,
            frac.values,
            where="post",
            label=f"{label} ({sum(r.reached for r in runs)}/{len(runs)})",
        )
    ax.set_xlabel("env steps")
    ax.set_ylabel("fraction of seeds at 0.8 success")
    ax.set_ylim(0, 1.02)
    ax.grid(alpha=0.3)
    ax.legend(loc="lower right")
    ax.set_title("Point-insertion: env steps to 0.8 training success (Kaplan-Meier)")
    fig.tight_layout()
    out.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(out, dpi=110)


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("results", type=Path, help="the grid's results folder (der experiment's out)")
    ap.add_argument("--eval", action="store_true", help="play every final policy greedily (der eval) first")
    ap.add_argument("--plot", type=Path, help="write the Kaplan-Meier figure here")
    ap.add_argument("--json", type=Path, help="write the figures here")
    args = ap.parse_args()
    dirs = sorted(d for d in args.results.iterdir() if (d / "summary.json").is_file())
    if not dirs:
        print(f"{args.results}: no finished run (no summary.json)", file=sys.stderr)
        return 2
    if args.eval:
        for d in dirs:
            print(f"der eval {d.name} ...", flush=True)
            evaluate(d)
    runs = [read_run(d) for d in dirs]
    arms = sorted({r.workers for r in runs})
    if len(arms) != 2:
        print(f"{args.results}: runs of {arms} workers; the protocol compares two arms", file=sys.stderr)
        return 2
    few = sorted((r for r in runs if r.workers == arms[0]), key=lambda r: r.seed)
    many = sorted((r for r in runs if r.workers == arms[1]), key=lambda r: r.seed)
    print("| workers | seed | env steps to 0.8 | stopped by | greedy success (20 seeds) |")
    print("|---|---|---|---|---|")
    for r in few + many:
        steps = f"{r.steps:,.0f}" if r.reached else f"> {r.steps:,.0f} (censored)"
        greedy = "-" if r.greedy is None else f"{r.greedy:.2f}"
        print(f"| {r.workers} | {r.seed} | {steps} | {r.reason} | {greedy} |")
    out = claim(few, many)
    for arm, rs in (("few", few), ("many", many)):
        g = [r.greedy for r in rs if r.greedy is not None]
        out.setdefault("greedy_success_mean", {})[arm] = float(np.mean(g)) if g else None
    lo, hi = out["median_ratio_ci95"]
    m, f, ms = arms[1], arms[0], out["median_steps"]
    print(f"\n{m} workers against {f}: median env steps {ms['many']:,.0f} against {ms['few']:,.0f}, ratio "
          f"{out['median_ratio']:.2f} [{lo:.2f}, {hi:.2f}] (95% bootstrap)")  # fmt: skip
    u, p, lr = out["mann_whitney_u"], out["p_within_factor"], out["logrank_p"]
    print(f"one-sided Mann-Whitney, {m}-worker steps < {FACTOR:g} x {f}-worker steps: U {u:.1f}, p {p:.4f}; "
          f"log-rank p {lr:.3f}")  # fmt: skip
    print(f"{out['runs_within_factor_of_few_median']}/{len(many)} runs within {FACTOR:g} x the {f}-worker "
          f"median; the claim {'holds' if out['holds'] else 'is NOT shown'} at alpha 0.05")  # fmt: skip
    if args.plot:
        plot(few, many, (f"{arms[0]} workers", f"{arms[1]} workers"), args.plot)
    if args.json:
        args.json.write_text(json.dumps({**out, "runs": [r.__dict__ for r in runs]}, indent=1) + "\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
