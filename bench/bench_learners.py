"""der's DDPG, TD3 and SAC against Stable-Baselines3's, per env step and per second (issue 9); run by hand.

Each arm is a real run: der as `der run` (every service its own process, over Zenoh) with one env worker,
SB3 as its own `model.learn()` in a child process. Both have one torch thread, the same networks
(64x64 actor and critic), batch 256, the same replay ratio (256 trained samples per env step: SB3's
train_freq=1, gradient_steps=1; der's learner.replay_ratio=256), the same first 1,000 uniform random
actions, the same Gaussian exploration noise for DDPG and TD3 (std in [-1, 1] policy units), gamma 0.99.
Everything else is each library's default (der: n-step 3, PER, Huber loss, observation normalisation,
DER on with the agent's own successes; SB3: 1-step, uniform replay, MSE; both: Polyak targets, tau
0.005). A third arm, `der-wide`, runs der with more workers and a
lower replay ratio, for the wall-clock comparison (it spends the env-step budget sooner, so the arms are
compared at half and all of the time both ran).

A run's score at a budget is the mean return of its training episodes (with their exploration noise,
as both libraries report them) that ended in the window before it: per env step, the task's `window`
(2,000 steps on Pendulum, 3,000 on InvertedPendulum); per second of training, the last 20% of the
time. Seeds give a mean and a 95% t-interval.

    python bench/bench_learners.py                      # Pendulum, InvertedPendulum x 3 algos x 5 seeds
    python bench/bench_learners.py --tasks pendulum --algos td3 --seeds 0,1
    python bench/bench_learners.py --report-only        # tables and plot from the runs already made

Runs are kept under --out (default runs/bench-learners/): one that finished is not rerun. Results go to
<out>/results.json, results.md, learners_steps.png and learners_time.png; copy them into docs/benchmarks.md
(and docs/images/) by hand. Each line of results.md also gives the late collapses of both libraries by
the same test (`late_collapse`).
"""

from __future__ import annotations

import argparse
import json
import math
import os
import shutil
import subprocess
import sys
import time
from pathlib import Path
from typing import Any

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
sys.path.insert(0, str(ROOT / "bench"))

from timing import bench_line, free_port  # noqa: E402

HIDDEN = [64, 64]
BATCH = 256
RATIO = 256  # trained samples per env step, both libraries
LEARNING_STARTS = 1000
GAMMA = 0.99

# Per task: the env, its budget, the noise std of DDPG/TD3 (policy units), der's config overrides.
TASKS: dict[str, dict[str, Any]] = {
    "pendulum": {
        "env_id": "Pendulum-v1", "kwargs": {}, "steps": 20_000, "window": 2_000, "noise": 0.1,
        "der": ["env.success=return_threshold", "env.return_threshold=-200"],
    },
    "inverted-pendulum": {
        "env_id": "InvertedPendulum-v5", "kwargs": {}, "steps": 15_000, "window": 3_000, "noise": 0.1,
        "der": ["env.success=return_threshold", "env.return_threshold=950"],
    },
    "point-insertion": {
        "env_id": "point-insertion", "kwargs": {"success_reward": 10.0}, "steps": 30_000, "window": 3_000,
        "noise": 0.5, "der": ["env.success=auto", "env.kwargs={success_reward: 10.0}"],
    },
}  # fmt: skip
ALGOS = ("ddpg", "td3", "sac")
WIDE_WORKERS, WIDE_RATIO = 2, 64  # der-wide: more env steps per second, fewer updates per step


def _t95(n: int) -> float:
    """Two-sided 95% Student t quantile for n - 1 degrees of freedom (n <= 10; normal beyond)."""
    table = {2: 12.706, 3: 4.303, 4: 3.182, 5: 2.776, 6: 2.571, 7: 2.447, 8: 2.365, 9: 2.306, 10: 2.262}
    return table.get(n, 1.96)


def mean_ci(values: list[float]) -> tuple[float, float]:
    """(mean, half-width of the 95% t-interval); the half-width is nan for one value."""
    v = np.asarray([x for x in values if np.isfinite(x)], dtype=np.float64)
    if len(v) == 0:
        return float("nan"), float("nan")
    if len(v) == 1:
        return float(v[0]), float("nan")
    return float(v.mean()), float(_t95(len(v)) * v.std(ddof=1) / math.sqrt(len(v)))


# ---- the two kinds of run ------------------------------------------------------------------------
def run_der(task: str, algo: str, seed: int, run_dir: Path, wide: bool, extra: list[str]) -> None:
    """One der arm; `extra` (--der-set) overrides come after the bench's own, for a variant of der."""
    t = TASKS[task]
    workers, ratio = (WIDE_WORKERS, WIDE_RATIO) if wide else (1, RATIO)
    # With N workers the Ape-X schedule gives worker 0 the std 0.4 * noise_scale.
    sets = [
        f"env.id={t['env_id']}", *t["der"], f"seed={seed}", f"out_dir={run_dir.parent}",
        f"run_id={run_dir.name}", f"bus.hub=tcp/127.0.0.1:{free_port()}", "replay.num_shards=1",
        "replay.capacity_total=1000000", f"actor.workers={workers}", "actor.noise_type=gaussian",
        f"actor.noise_scale={t['noise'] / 0.4}", f"actor.exploration_steps={LEARNING_STARTS}",
        "actor.max_steps_per_s=null", f"learner.algorithm={algo}", f"learner.hidden={HIDDEN}",
        f"learner.train_batch_size={BATCH}", f"learner.learning_starts={LEARNING_STARTS}",
        f"learner.replay_ratio={ratio}", f"actor.gamma={GAMMA}", "learner.min_iter_time_s=5",
        "stop.success_rate=null", f"stop.env_steps={t['steps']}", "stop.time_s=3600", *extra,
    ]  # fmt: skip
    cmd = [str(Path(sys.executable).parent / "der"), "run", str(ROOT / "configs/gymnasium.yaml")]
    for s in sets:
        cmd += ["--set", s]
    if run_dir.exists():  # an interrupted run of an earlier bench: start it again
        shutil.rmtree(run_dir)
    log = run_dir.parent / f"{run_dir.name}.log"
    with open(log, "w") as f:
        rc = subprocess.call(cmd, cwd=ROOT, stdout=f, stderr=subprocess.STDOUT)
    if rc != 0:
        raise RuntimeError(f"der run failed (exit {rc}); see {log}")
    eps = np.genfromtxt(run_dir / "episodes.csv", delimiter=",", names=True, dtype=None, encoding=None)
    summary = json.loads((run_dir / "summary.json").read_text())
    episodes = [
        [int(e["env_steps"]), float(e["time_s"]), float(e["episode_return"])] for e in np.atleast_1d(eps)
    ]
    _write(run_dir / "episodes.json", {"episodes": episodes, "replay_ratio": summary.get("replay_ratio"),
                                       "updates": summary.get("learner_updates")})  # fmt: skip


def sb3_child(task: str, algo: str, seed: int, out: Path) -> None:
    """One SB3 run (in its own process): episodes as (env steps, seconds since learn(), return)."""
    import gymnasium as gym
    import torch
    from stable_baselines3 import DDPG, SAC, TD3
    from stable_baselines3.common.callbacks import BaseCallback
    from stable_baselines3.common.monitor import Monitor
    from stable_baselines3.common.noise import NormalActionNoise

    import shared.envs  # noqa: F401 - registers point-insertion

    torch.set_num_threads(1)
    t = TASKS[task]
    env = Monitor(gym.make(shared.envs.resolve_env_id(t["env_id"]), **t["kwargs"]))
    kw: dict[str, Any] = dict(
        # RATIO = batch_size x gradient_steps / train_freq
        learning_starts=LEARNING_STARTS, batch_size=BATCH, train_freq=1, gradient_steps=1,
        gamma=GAMMA, policy_kwargs={"net_arch": HIDDEN}, seed=seed, device="cpu", buffer_size=1_000_000,
    )  # fmt: skip
    if algo != "sac":
        # SB3 adds action noise to the action scaled to [-1, 1] and clips there (OffPolicyAlgorithm.
        # _sample_action): its sigma is in policy units already, as der's.
        dims = env.action_space.shape
        kw["action_noise"] = NormalActionNoise(np.zeros(dims), t["noise"] * np.ones(dims))
    model = {"ddpg": DDPG, "td3": TD3, "sac": SAC}[algo]("MlpPolicy", env, **kw)
    episodes: list[list[float]] = []

    class Record(BaseCallback):
        def _on_training_start(self) -> None:
            self.t0 = time.monotonic()

        def _on_step(self) -> bool:
            for info in self.locals.get("infos", []):
                if "episode" in info:
                    episodes.append(
                        [self.num_timesteps, time.monotonic() - self.t0, float(info["episode"]["r"])]
                    )
            return True

    model.learn(total_timesteps=t["steps"], callback=Record())
    _write(out, {"episodes": episodes, "replay_ratio": RATIO, "updates": int(model._n_updates)})


def run_sb3(task: str, algo: str, seed: int, run_dir: Path) -> None:
    run_dir.mkdir(parents=True, exist_ok=True)
    steps = str(TASKS[task]["steps"])
    cmd = [sys.executable, __file__, "--child", task, algo, str(seed), steps, str(run_dir / "episodes.json")]
    with open(run_dir / "log.txt", "w") as f:
        rc = subprocess.call(cmd, cwd=ROOT, stdout=f, stderr=subprocess.STDOUT)
    if rc != 0:
        raise RuntimeError(f"SB3 run failed (exit {rc}); see {run_dir / 'log.txt'}")


def _write(path: Path, data: Any) -> None:
    tmp = path.with_suffix(".tmp")
    tmp.write_text(json.dumps(data))
    tmp.replace(path)


# ---- scores ----------------------------------------------------------------------------------------
def score_at_steps(episodes: np.ndarray, budget: float, window: float) -> float:
    """Mean return of the episodes that ended in (budget - window, budget] env steps."""
    sel = (episodes[:, 0] > budget - window) & (episodes[:, 0] <= budget)
    return float(episodes[sel, 2].mean()) if sel.any() else float("nan")


def score_at_time(episodes: np.ndarray, t: float) -> float:
    """Mean return of the episodes that ended in the last 20% of the first t seconds; a run that had
    finished by then is scored on its last 20% (what it had reached)."""
    end = min(t, float(episodes[-1, 1]))
    sel = (episodes[:, 1] > 0.8 * end) & (episodes[:, 1] <= end)
    return float(episodes[sel, 2].mean()) if sel.any() else float("nan")


def late_collapse(episodes: np.ndarray, window: float, steps: int, drop: float) -> bool:
    """Whether the final window is `drop` or more below the best window after the first quarter."""
    grid = np.arange(steps, steps / 4 - 1, -window)[::-1]  # windows back from the end, the last one included
    scores = [score_at_steps(episodes, b, window) for b in grid]
    scores = [s for s in scores if np.isfinite(s)]
    return bool(scores) and max(scores) - scores[-1] >= drop


def return_scale(runs: list[np.ndarray], window: float, steps: int) -> float:
    """The returns the runs span on a task: from the median of their first windows (near a random
    policy's) to the best window any of them reached. A task's own scale, the same for both libraries."""
    grid = np.arange(window, steps + 1, window)
    windows = [[score_at_steps(e, b, window) for b in grid] for e in runs]
    first = np.nanmedian([w[0] for w in windows])
    return float(np.nanmax([np.nanmax(w) for w in windows]) - first)


COLLAPSE_DROP = 0.2  # a late collapse loses this fraction of the task's return scale from the best window
ARMS = ("der", "sb3", "der-wide")


def load_runs(out: Path, tasks: list[str], algos: list[str], seeds: list[int]) -> dict:
    runs: dict[tuple[str, str, str], list[np.ndarray]] = {}
    for task in tasks:
        for algo in algos:
            for arm in ARMS:
                for seed in seeds:
                    f = out / f"{task}-{algo}-{arm}-s{seed}" / "episodes.json"
                    if f.is_file():
                        eps = np.asarray(json.loads(f.read_text())["episodes"], dtype=np.float64)
                        if len(eps):
                            runs.setdefault((task, algo, arm), []).append(eps)
    return runs


def _md_row(task: str, label: str, budget: str, der: list[float], sb3: list[float], collapse: str) -> str:
    (dm, dh), (bm, bh) = mean_ci(der), mean_ci(sb3)
    within = "yes" if dm >= np.nanmin(sb3) else "no"
    spread = f"{np.nanmin(sb3):.1f}..{np.nanmax(sb3):.1f}"
    cells = [task, label, budget, f"{dm:.1f} ± {dh:.1f}", f"{bm:.1f} ± {bh:.1f}", spread, within, collapse]
    return "| " + " | ".join(cells) + " |"


def report(out: Path, tasks: list[str], algos: list[str], seeds: list[int]) -> list[str]:
    """results.md, results.json and the two plots from the runs under `out`; returns the bench lines."""
    runs = load_runs(out, tasks, algos, seeds)
    lines: list[str] = []
    md = [
        "| task | algorithm | budget | der (mean ± 95% CI) | SB3 (mean ± 95% CI) | SB3 seeds (min..max) "
        "| der within SB3 spread or better | late collapse: der / SB3 |",
        "|---|---|---|---|---|---|---|---|",
    ]
    results: dict[str, Any] = {}
    for task in tasks:
        t = TASKS[task]
        for algo in algos:
            der, sb3 = runs.get((task, algo, "der"), []), runs.get((task, algo, "sb3"), [])
            if not der or not sb3:
                continue
            drop = COLLAPSE_DROP * return_scale([*der, *sb3], t["window"], t["steps"])
            # The same test for both libraries: a collapse is a property of the algorithm on the task
            # as much as of the implementation (SB3's seeds only collapse once they have learned).
            win, steps = t["window"], t["steps"]
            c_der, c_sb3 = [sum(late_collapse(e, win, steps, drop) for e in r) for r in (der, sb3)]
            collapsed = f"{c_der} of {len(der)} / {c_sb3} of {len(sb3)}"
            for budget in (t["steps"] // 4, t["steps"] // 2, t["steps"]):
                d = [score_at_steps(e, budget, t["window"]) for e in der]
                b = [score_at_steps(e, budget, t["window"]) for e in sb3]
                md.append(_md_row(task, algo, f"{budget:,} steps", d, b, collapsed))
                results[f"{task}/{algo}/{budget}steps"] = {"der": d, "sb3": b}
                if budget == t["steps"]:
                    name = f"learners_{task}_{algo}_{budget}steps"
                    lines.append(bench_line(name, mean_ci(d)[0], mean_ci(b)[0], "mean_return", 1))
            # Wall clock: at half and all of the time both arms ran (the shorter of their median run times;
            # der-wide spends the same env-step budget sooner).
            t_sb3 = float(np.median([e[-1, 1] for e in sb3]))
            for arm in ("der", "der-wide"):
                got = runs.get((task, algo, arm), [])
                t_both = min(t_sb3, float(np.median([e[-1, 1] for e in got]))) if got else 0.0
                for frac in (0.5, 1.0) if got else ():
                    tt = frac * t_both
                    d, b = [score_at_time(e, tt) for e in got], [score_at_time(e, tt) for e in sb3]
                    md.append(_md_row(task, f"{algo} ({arm})", f"{tt:.0f} s", d, b, ""))
                    results[f"{task}/{algo}/{arm}/{tt:.0f}s"] = {"der": d, "sb3": b}
                    if frac == 1.0:
                        name = f"learners_{task}_{algo}_{arm}_{tt:.0f}s"
                        lines.append(bench_line(name, mean_ci(d)[0], mean_ci(b)[0], "mean_return", 1))
    (out / "results.md").write_text("\n".join(md) + "\n")
    _write(out / "results.json", results)
    _plot(out, runs, tasks, algos)
    return lines


def _plot(out: Path, runs: dict, tasks: list[str], algos: list[str]) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    colors = {"der": "tab:blue", "sb3": "tab:orange", "der-wide": "tab:green"}
    labels = {
        "der": "der, 1 worker",
        "sb3": "SB3",
        "der-wide": f"der, {WIDE_WORKERS} workers, ratio {WIDE_RATIO}",
    }
    for axis in ("steps", "time"):
        fig, axes = plt.subplots(
            len(tasks), len(algos), figsize=(4.2 * len(algos), 3.2 * len(tasks)), squeeze=False
        )
        for i, task in enumerate(tasks):
            t = TASKS[task]
            for j, algo in enumerate(algos):
                ax = axes[i][j]
                for arm in ARMS:
                    got = runs.get((task, algo, arm), [])
                    if not got or (axis == "steps" and arm == "der-wide"):
                        continue
                    if axis == "steps":
                        xs = np.linspace(t["window"], t["steps"], 20)
                        ys = np.array([[score_at_steps(e, x, t["window"]) for x in xs] for e in got])
                    else:
                        end = max(e[-1, 1] for e in got)
                        xs = np.linspace(0.1 * end, end, 20)  # the first seconds hold too few episodes
                        ys = np.array([[score_at_time(e, x) for x in xs] for e in got])
                    stats = [mean_ci(list(ys[:, k])) for k in range(len(xs))]
                    m = np.array([s[0] for s in stats])
                    h = np.nan_to_num(np.array([s[1] for s in stats]))
                    ax.plot(xs, m, color=colors[arm], label=f"{labels[arm]} (n={len(got)})")
                    ax.fill_between(xs, m - h, m + h, color=colors[arm], alpha=0.2)
                ax.set_title(f"{task}, {algo}")
                ax.set_xlabel("env steps" if axis == "steps" else "training time (s)")
                ax.set_ylabel("mean training-episode return")
                ax.grid(alpha=0.3)
                ax.legend(fontsize=7)
        fig.suptitle("der vs Stable-Baselines3: mean of seeds, 95% t-interval bands")
        fig.tight_layout()
        fig.savefig(out / f"learners_{axis}.png", dpi=110)
        plt.close(fig)


def main() -> None:
    ap = argparse.ArgumentParser(
        description=__doc__.splitlines()[0],
        formatter_class=argparse.RawDescriptionHelpFormatter,
        epilog=__doc__,
    )
    ap.add_argument(
        "--tasks", default="pendulum,inverted-pendulum", help=f"comma-separated, of {', '.join(TASKS)}"
    )
    ap.add_argument("--algos", default=",".join(ALGOS), help="comma-separated, of ddpg, td3, sac")
    ap.add_argument("--seeds", default="0,1,2,3,4")
    ap.add_argument("--arms", default=",".join(ARMS), help="comma-separated, of der, sb3, der-wide")
    ap.add_argument("--out", default=str(ROOT / "runs" / "bench-learners"))
    ap.add_argument("--steps", type=int, help="env-step budget of every task (a quick look)")
    ap.add_argument("--report-only", action="store_true", help="only tables and plots from existing runs")
    ap.add_argument(
        "--der-set", action="append", default=[], metavar="KEY=VALUE",
        help="an extra der config override for the der arms (repeatable), e.g. learner.obs_norm=false; "
        "give such a variant its own --out (with the SB3 runs copied or linked in, to reuse them)",
    )  # fmt: skip
    ap.add_argument(
        "--child", nargs=5, metavar=("TASK", "ALGO", "SEED", "STEPS", "OUT"), help=argparse.SUPPRESS
    )
    args = ap.parse_args()
    if args.child:
        task, algo, seed, steps, path = args.child
        TASKS[task]["steps"] = int(steps)
        sb3_child(task, algo, int(seed), Path(path))
        return
    tasks, algos = args.tasks.split(","), args.algos.split(",")
    seeds, arms = [int(s) for s in args.seeds.split(",")], args.arms.split(",")
    for name, values, known in (("tasks", tasks, TASKS), ("algos", algos, ALGOS), ("arms", arms, ARMS)):
        bad = [v for v in values if v not in known]
        if bad:
            ap.error(f"--{name}: unknown {bad}; expected some of {', '.join(known)}")
    if "sb3" in arms and not args.report_only:
        try:
            import stable_baselines3  # noqa: F401
        except ImportError:
            ap.error(
                "the SB3 arm needs stable-baselines3: pip install -e '.[bench]' (or stable-baselines3==2.9.0)"
            )
    if args.steps:
        for t in TASKS.values():
            t["steps"], t["window"] = args.steps, max(args.steps // 10, 1)
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    todo = [(t, a, arm, s) for t in tasks for a in algos for s in seeds for arm in arms]
    for k, (task, algo, arm, seed) in enumerate(todo, 1):
        run_dir = out / f"{task}-{algo}-{arm}-s{seed}"
        if args.report_only or (run_dir / "episodes.json").is_file():
            continue
        t0 = time.monotonic()
        print(f"[{k}/{len(todo)}] {task} {algo} {arm} seed {seed} ...", end=" ", flush=True)
        if arm == "sb3":
            run_sb3(task, algo, seed, run_dir)
        else:
            run_der(task, algo, seed, run_dir, wide=arm == "der-wide", extra=args.der_set)
        print(f"{time.monotonic() - t0:.0f} s", flush=True)
    for line in report(out, tasks, algos, seeds):
        print(line)
    print(f"tables: {out / 'results.md'}; plots: {out / 'learners_steps.png'}, {out / 'learners_time.png'}")


if __name__ == "__main__":
    os.environ.setdefault("OMP_NUM_THREADS", "1")
    main()
