"""Issue 33's single-process reference: der's own DDPG, replay shards, n-step, noise and normaliser, fed by
N simulated workers in lock-step, with no transport at all.

The workers step round-robin (every worker runs at the same rate, as `der run` paces them), each with
its own env, seed, Ape-X noise scale (actor.noise_scale * 0.4^(1+7i/(N-1))), random warm-up and a
policy and normaliser copy refreshed as a der worker's (its share of actor.exploration_steps and
actor.weight_sync_steps, services/actor/rollout.per_worker_steps; `--set
actor.exploration_steps=1000N --set actor.weight_sync_steps=400N` gives the per-worker counts of main
before issue 33). Every worker's n-step rows go in fragments of actor.sample_batch_size to a random shard;
the learner samples a random shard and trains `--updates-per-step` batches per env step (der run's
learner holds about 0.6-1.2 at 300 env steps/s on this machine). Human demos and the DER refresh are
as `der run` does them (replay.structure, der.refresh_interval, a uniform pick from the successes).

So whatever a `der run` with N workers shows and this does not comes from the distributed path (data
faults, timing); what both show comes from the data mix itself.

    python scripts/many_workers_reference.py --workers 30 --seed 0 [--set KEY=VALUE ...] [--out DIR]
    python scripts/many_workers_reference.py --summarize DIR

A row per `--report-every` env steps goes to stdout and DIR/<name>.json: env steps, success rate and
mean return of the training episodes finished in that window, the greedy policy's success on 20 fixed
env seeds (`--eval-every`), the learner's mean Q and critic loss.
"""

from __future__ import annotations

import argparse
import copy
import glob
import json
import random
import sys
import time
from pathlib import Path

import numpy as np
import torch

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
torch.set_num_threads(1)

EVAL_SEEDS = [900_000 + i for i in range(20)]


class SimWorker:
    """One worker's env, noise, n-step and fragment state, and its stale policy copy."""

    def __init__(self, cfg, index: int, spec, actor, norm, make_env, cfg_noise_mix: str = "ape-x") -> None:
        from services.actor.rollout import (
            FragmentBuffer,
            GaussianNoise,
            OUNoise,
            per_worker_noise_scale,
            per_worker_steps,
        )
        from services.actor.worker import worker_seed
        from shared.envs.success import SuccessRule
        from shared.nstep import NStepAccumulator

        a = cfg.actor
        self.cfg, self.index = cfg, index
        self.seed = worker_seed(cfg, "actor0", index)
        self.rng = np.random.default_rng(self.seed)
        # --noise-mix two: worker i explores as worker i % 2 of two would (an ablation of the Ape-X schedule)
        mix = (index % 2, 2) if cfg_noise_mix == "two" else (index, a.workers)
        scale = per_worker_noise_scale(a.noise_scale, *mix)
        self.noise = (
            OUNoise(spec.act_dim, theta=a.ou_theta, sigma=a.ou_sigma, scale=scale, rng=self.rng)
            if a.noise_type == "ou"
            else GaussianNoise(spec.act_dim, scale=scale, rng=self.rng)
        )
        self.env = make_env(cfg.env.id, **cfg.env.kwargs)
        self.nstep = NStepAccumulator(a.n_step, a.gamma, spec.obs_dim, spec.act_dim)
        self.frags = FragmentBuffer(a.sample_batch_size)
        self.rule = SuccessRule.for_env(cfg.env)
        self.act_dim = spec.act_dim
        self.steps = self.episodes = 0
        self.last_sync = -(10**9)
        self.exploration_steps = per_worker_steps(a.exploration_steps, a.workers)
        self.sync_every = per_worker_steps(a.weight_sync_steps, a.workers, least=1)
        self.actor, self.norm = actor, norm
        self.unsent_obs: list[np.ndarray] = []  # observations not yet in the learner's normaliser
        self._reset()

    def take_obs(self) -> np.ndarray:
        out, self.unsent_obs = np.asarray(self.unsent_obs, np.float64), []
        return out

    def _reset(self) -> None:
        self.ep_seed = self.seed * 7919 + self.episodes
        self.obs, _ = self.env.reset(seed=self.ep_seed)
        self.ep = {"obs": [self.obs], "action": [], "reward": []}
        self.unsent_obs.append(self.obs)
        self.rule.reset()
        self.noise.reset()

    def sync(self, actor, norm) -> None:
        self.actor, self.norm = copy.deepcopy(actor), copy.deepcopy(norm)
        self.last_sync = self.steps

    def act(self) -> np.ndarray:
        if self.steps < self.exploration_steps:
            return self.rng.uniform(-1.0, 1.0, self.act_dim).astype(np.float32)
        x = torch.from_numpy(self.norm.normalize(np.asarray(self.obs, np.float32))[None])
        with torch.no_grad():
            a = self.actor(x)[0].numpy()
        return np.clip(a + self.noise.sample(), -1.0, 1.0).astype(np.float32)

    def step(self, action: np.ndarray):
        """One env step; returns (fragments ready, finished episode or None)."""
        next_obs, reward, term, trunc, info = self.env.step(action)
        self.steps += 1
        self.rule.update(reward, term, trunc, info)
        self.ep["obs"].append(next_obs)
        self.unsent_obs.append(next_obs)
        self.ep["action"].append(action)
        self.ep["reward"].append(reward)
        frags = self.frags.add(self.nstep.push(self.obs, action, reward, next_obs, term, trunc))
        self.obs = next_obs
        done = None
        if term or trunc:
            done = (self.ep, bool(term), self.rule.success())
            self.episodes += 1
            self._reset()
        return frags, done


def evaluate(cfg, actor, norm, make_env) -> tuple[float, float]:
    """Greedy success rate and mean return on EVAL_SEEDS."""
    env = make_env(cfg.env.id, **cfg.env.kwargs)
    wins, rets = 0, []
    for s in EVAL_SEEDS:
        obs, _ = env.reset(seed=s)
        ret, done, info, term = 0.0, False, {}, False
        while not done:
            x = torch.from_numpy(norm.normalize(np.asarray(obs, np.float32))[None])
            with torch.no_grad():
                a = actor(x)[0].numpy()
            obs, r, term, trunc, info = env.step(a)
            ret += float(r)
            done = term or trunc
        wins += bool(info.get("is_success", term))
        rets.append(ret)
    env.close()
    return wins / len(EVAL_SEEDS), float(np.mean(rets))


def run(args) -> dict:
    from services.learner.algorithms.registry import make_learner
    from services.replay.buffer import ReplayShard
    from services.replay.zone import demos_for_shard
    from shared.config import load_config
    from shared.envs import make_env
    from shared.normalize import RunningMeanStd
    from shared.nstep import nstep_episode
    from shared.protocol.transitions import SOURCE_POOL
    from shared.spec import human_demos, run_spec

    overrides = [f"actor.workers={args.workers}", f"seed={args.seed}", *args.set]
    cfg = load_config(args.config, overrides, warn=lambda m: None)
    spec = run_spec(cfg)
    a, r, lc = cfg.actor, cfg.replay, cfg.learner
    algo = make_learner(lc.model_dump(), spec.obs_dim, spec.act_dim, seed=cfg.seed)
    norm = RunningMeanStd(spec.obs_dim, clip=lc.obs_clip)
    shards = [ReplayShard.for_run(cfg, spec.obs_dim, spec.act_dim, k) for k in range(r.num_shards)]
    if r.structure != "none":
        demos = human_demos(cfg)
        for k, shard in enumerate(shards):
            ids = demos_for_shard(r.structure, k, r.num_shards, len(demos))
            shard.load_human_demos([
                nstep_episode(demos[i]["obs"], demos[i]["action"], demos[i]["reward"],
                              demos[i]["terminated"], a.n_step, a.gamma) for i in ids
            ])  # fmt: skip
    refreshed_at = [0] * len(shards)
    pool: list[tuple] = []
    rng = random.Random(cfg.seed + 99)
    workers = [SimWorker(cfg, i, spec, algo.actor, norm, make_env, args.noise_mix) for i in range(a.workers)]
    for w in workers:
        w.sync(algo.actor, norm)
    env_steps, credit, metrics = 0, 0.0, {}
    window = {"episodes": 0, "successes": 0, "returns": []}
    rows, t0, max_abs_q = [], time.monotonic(), 0.0
    eval_success = eval_return = float("nan")
    while env_steps < args.env_steps:
        for w in workers:
            if w.steps - w.last_sync >= w.sync_every:
                w.sync(algo.actor, norm)
            frags, finished = w.step(w.act())
            env_steps += 1
            for frag in frags:
                shard = rng.choice(shards)
                shard.add(dict(frag), checked=True)
                k = shards.index(shard)
                due = shard.inserted["agent"] - refreshed_at[k] >= cfg.der.refresh_interval
                if cfg.der.enabled and pool and due:
                    refreshed_at[k] = shard.inserted["agent"]
                    obs, act, rew = pool[rng.randrange(len(pool))]
                    shard.add_demo_episode(nstep_episode(obs, act, rew, True, a.n_step, a.gamma), SOURCE_POOL)
            # As der: a worker's observations reach the normaliser when its episode ends (with
            # --norm-every K, also every K of its steps).
            flush = finished is not None or (args.norm_every and w.steps % args.norm_every == 0)
            if flush and lc.obs_norm and w.unsent_obs:
                norm.update(w.take_obs())
            if finished is not None:
                ep, term, success = finished
                window["episodes"] += 1
                window["successes"] += success
                window["returns"].append(float(np.sum(ep["reward"])))
                if success:
                    pool.append((np.asarray(ep["obs"], np.float32), np.asarray(ep["action"], np.float32),
                                 np.asarray(ep["reward"], np.float32)))  # fmt: skip
            agent_rows = sum(s.inserted["agent"] for s in shards)
            # --wait-for-norm: training also waits for the normaliser's first statistics.
            if agent_rows >= lc.learning_starts and (norm.count > 0 or not args.wait_for_norm):
                credit += args.updates_per_step
                while credit >= 1.0:
                    credit -= 1.0
                    shard = rng.choice(shards)
                    cols, s = shard.sample_packed(lc.train_batch_size)
                    batch = {k: np.array(v) for k, v in cols.items()}
                    batch["obs"] = norm.normalize(batch["obs"])
                    batch["next_obs"] = norm.normalize(batch["next_obs"])
                    m, td = algo.update(batch, s["weights"], metrics=algo.updates % 10 == 0)
                    shard.update_priorities(s["indices"], s["uids"], td)
                    if m:
                        metrics = m
                        max_abs_q = max(max_abs_q, abs(m["mean_q"]))
            if env_steps % args.eval_every == 0:
                eval_success, eval_return = evaluate(cfg, algo.actor, norm, make_env)
            if env_steps % args.report_every == 0:
                row = {
                    "env_steps": env_steps, "episodes": window["episodes"],
                    "success": window["successes"] / max(window["episodes"], 1),
                    "return": float(np.mean(window["returns"])) if window["returns"] else float("nan"),
                    "eval_success": eval_success, "eval_return": eval_return,
                    "mean_q": metrics.get("mean_q", float("nan")),
                    "critic_loss": metrics.get("critic_loss", float("nan")), "updates": algo.updates,
                    "max_priority": max(s.max_priority for s in shards), "pool": len(pool),
                    "wall_s": round(time.monotonic() - t0, 1),
                }  # fmt: skip
                rows.append(row)
                window = {"episodes": 0, "successes": 0, "returns": []}
                cells = (f"{k}={v:.4g}" if isinstance(v, float) else f"{k}={v}" for k, v in row.items())
                print(" ".join(cells), flush=True)
            if env_steps >= args.env_steps:
                break
    return {"workers": a.workers, "seed": cfg.seed, "set": args.set,
            "updates_per_step": args.updates_per_step, "rows": rows, "max_abs_mean_q": max_abs_q}  # fmt: skip


def summarize(directory: str) -> None:
    """Per run: env steps to training success >= 0.8 and greedy success >= 0.8, largest |mean Q|."""
    for f in sorted(glob.glob(str(Path(directory) / "*.json"))):
        rec = json.loads(Path(f).read_text())
        rows = rec["rows"]
        first = next((x["env_steps"] for x in rows if x["success"] >= 0.8), None)
        first_eval = next((x["env_steps"] for x in rows if x["eval_success"] >= 0.8), None)
        print(f"{Path(f).stem:40s} train>=0.8 at {first}  greedy>=0.8 at {first_eval}  "
              f"max|Q| {rec['max_abs_mean_q']:.3g}")  # fmt: skip


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0], epilog=__doc__,
                                 formatter_class=argparse.RawDescriptionHelpFormatter)  # fmt: skip
    ap.add_argument("--config", default="configs/point-insertion.yaml")
    ap.add_argument("--workers", type=int, default=2)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--set", action="append", default=[], metavar="KEY=VALUE", help="a config override")
    ap.add_argument("--env-steps", type=int, default=40_000)
    ap.add_argument("--updates-per-step", type=float, default=0.8, help="learner batches per env step")
    ap.add_argument("--report-every", type=int, default=1000)
    ap.add_argument("--eval-every", type=int, default=2000)
    ap.add_argument("--noise-mix", choices=("ape-x", "two"), default="ape-x",
                    help="ape-x: worker i of N gets 0.4^(1+7i/(N-1)); two: worker i gets what worker "
                    "i %% 2 of 2 would (an ablation)")  # fmt: skip
    ap.add_argument("--norm-every", type=int, default=0, metavar="K",
                    help="a worker's observations also reach the normaliser every K of its steps (0: only at "
                    "each episode's end, as der's workers send them)")  # fmt: skip
    ap.add_argument(
        "--wait-for-norm",
        action="store_true",
        help="training starts only once the normaliser holds statistics",
    )
    ap.add_argument("--name", default=None, help="file name of the record (default from the arguments)")
    ap.add_argument("--out", default="runs/many-workers-reference")
    ap.add_argument("--summarize", metavar="DIR")
    args = ap.parse_args()
    if args.summarize:
        summarize(args.summarize)
        return
    record = run(args)
    mix = (
        ("" if args.noise_mix == "ape-x" else f"_mix-{args.noise_mix}")
        + (f"_norm-every-{args.norm_every}" if args.norm_every else "")
        + ("_wait-for-norm" if args.wait_for_norm else "")
    )
    name = args.name or f"w{args.workers}_s{args.seed}{mix}" + "".join(f"_{s}" for s in args.set)
    Path(args.out).mkdir(parents=True, exist_ok=True)
    Path(args.out, f"{name}.json").write_text(json.dumps(record))


if __name__ == "__main__":
    main()
