"""Why der's DDPG learned slower per env step than SB3's (issue 9): a synchronous ablation.

One process, one env, one update of batch 256 per env step after 1,000 uniform random actions (SB3's
train_freq=1, gradient_steps=1), Gaussian exploration std 0.1 in policy units, 64x64 nets, for both
arms; every 2,500 env steps the deterministic policy is evaluated on 5 fixed-seed episodes. The der arm
runs der's own pure modules (DDPG, the replay shard's PER, the worker's n-step accumulator and noise, the
normaliser) in lock-step, so what differs from SB3 is the learner's maths and settings, not distribution.
It is a diagnostic, not the training loop: `der run` and bench/bench_learners.py measure the services.

    python scripts/ablate_learner.py ARM SEED [--out DIR]
    python scripts/ablate_learner.py --summarize DIR [--points 5000,10000,15000,20000]

ARM: `sb3`, `der` (der's DDPG as configs/gymnasium.yaml set it before issue 9: hard target copies every
20,000 samples, PER alpha 0.5 / beta 0.4, n-step 3, Huber 1, actor loss x 0.1, obs normalisation), or
`der+LETTERS`, each letter one change towards SB3:
  a  Polyak targets, tau 0.005, every update    d  squared-error critic loss (MSE)
  b  uniform replay (alpha 0: IS weights 1)      e  actor loss coefficient 1.0
  c  1-step returns                              f  no observation normalisation
and optional suffixes: `@128` one update every second env step (replay ratio 128), `~X` exploration std X,
`^N` the exploring actor and normaliser are copies refreshed every N env steps (a worker's
weight_sync_steps). docs/experiments.md has what 3 seeds of each gave.

Environment variables: ABLATE_ENV (gymnasium id, default Pendulum-v1; e.g. InvertedPendulum-v5),
ABLATE_TOTAL (env steps, default 20000), ABLATE_EVAL_EVERY (env steps between evaluations, default 2500),
ABLATE_ACTOR_LR (the der arms' actor learning rate, default learner.actor_lr's 1e-3).
"""

from __future__ import annotations

import argparse
import copy
import glob
import json
import os
import sys
import time
from pathlib import Path

import gymnasium as gym
import numpy as np
import torch

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
torch.set_num_threads(1)

TOTAL = int(os.environ.get("ABLATE_TOTAL", "20000"))
EVAL_EVERY = int(os.environ.get("ABLATE_EVAL_EVERY", "2500"))
EVAL_SEEDS = [10_000 + i for i in range(5)]
LEARNING_STARTS = 1000
BATCH = 256
NOISE = 0.1  # std in [-1, 1] policy units
ENV_ID = os.environ.get("ABLATE_ENV", "Pendulum-v1")
ACTOR_LR = float(os.environ["ABLATE_ACTOR_LR"]) if os.environ.get("ABLATE_ACTOR_LR") else None


def evaluate(policy) -> float:
    env = gym.make(ENV_ID)
    returns = []
    for s in EVAL_SEEDS:
        obs, _ = env.reset(seed=s)
        done, ret = False, 0.0
        while not done:
            obs, r, term, trunc, _ = env.step(policy(obs))
            ret += float(r)
            done = term or trunc
        returns.append(ret)
    env.close()
    return float(np.mean(returns))


def run_sb3(seed: int) -> list[tuple[int, float]]:
    from stable_baselines3 import DDPG as SB3DDPG
    from stable_baselines3.common.callbacks import BaseCallback
    from stable_baselines3.common.noise import NormalActionNoise

    env = gym.make(ENV_ID)
    # SB3 adds the noise to the action scaled to [-1, 1] and clips there (OffPolicyAlgorithm._sample_action),
    # so sigma 0.1 is std 0.1 in policy units.
    model = SB3DDPG(
        "MlpPolicy", env, policy_kwargs={"net_arch": [64, 64]}, batch_size=BATCH,
        learning_starts=LEARNING_STARTS, action_noise=NormalActionNoise(np.zeros(1), NOISE * np.ones(1)),
        seed=seed, device="cpu",
    )  # fmt: skip
    evals: list[tuple[int, float]] = []

    class Evaluate(BaseCallback):
        def _on_step(self) -> bool:
            if self.num_timesteps % EVAL_EVERY == 0:
                evals.append(
                    (self.num_timesteps, evaluate(lambda o: model.predict(o, deterministic=True)[0]))
                )
            return True

    model.learn(total_timesteps=TOTAL, callback=Evaluate())
    return evals


def run_der(seed: int, changes: str, every: int, noise_std: float, sync: int) -> list[tuple[int, float]]:
    from services.actor.rollout import GaussianNoise
    from services.learner.algorithms.ddpg import DDPG, DDPGConfig
    from services.replay.buffer import ReplayShard
    from shared.actions import ActionScaler
    from shared.config import ActorConfig, LearnerConfig, ReplayConfig
    from shared.normalize import RunningMeanStd
    from shared.nstep import NStepAccumulator
    from shared.protocol.transitions import num_rows

    lc, rc, ac = LearnerConfig(), ReplayConfig(), ActorConfig()
    use_norm = "f" not in changes
    cfg = DDPGConfig(
        hidden=tuple(lc.hidden), actor_lr=ACTOR_LR or lc.actor_lr, critic_lr=lc.critic_lr,
        actor_loss_coeff=1.0 if "e" in changes else 0.1, critic_loss="mse" if "d" in changes else "huber",
        huber_delta=1.0, target_tau=0.005 if "a" in changes else None, target_update_samples=20_000,
        l2_reg=lc.l2_reg,
    )  # fmt: skip
    env = gym.make(ENV_ID)
    obs_dim, act_dim = env.observation_space.shape[0], env.action_space.shape[0]
    scaler = ActionScaler.for_space(env.action_space)
    ddpg = DDPG(obs_dim, act_dim, cfg, seed=seed)
    shard = ReplayShard(
        capacity=rc.shard_capacity, obs_dim=obs_dim, act_dim=act_dim, demo_capacity=0, der_enabled=False,
        alpha=0.0 if "b" in changes else 0.5, beta=0.4, eps=rc.eps, seed=seed * 1000 + 17,
    )  # fmt: skip
    norm = RunningMeanStd(obs_dim, clip=lc.obs_clip)
    nstep = NStepAccumulator(1 if "c" in changes else 3, ac.gamma, obs_dim, act_dim)
    rng = np.random.default_rng(seed)
    noise = GaussianNoise(act_dim, scale=noise_std, rng=np.random.default_rng(seed + 1))

    def normalised(x, stats):
        return stats.normalize(x) if use_norm else np.asarray(x, np.float32)

    acting = {"actor": ddpg.actor, "norm": norm}  # with sync: a worker's stale copies

    def explore(o):
        with torch.no_grad():
            x = torch.from_numpy(normalised(np.asarray(o, np.float32), acting["norm"])[None])
            a = acting["actor"](x)[0].numpy()
        return np.clip(a + noise.sample(), -1.0, 1.0).astype(np.float32)

    evals: list[tuple[int, float]] = []
    episode = 0
    obs, _ = env.reset(seed=seed * 7919)
    episode_obs = [obs]
    for t in range(1, TOTAL + 1):
        if t <= LEARNING_STARTS:
            action = rng.uniform(-1.0, 1.0, act_dim).astype(np.float32)
        else:
            if sync and (t - 1 - LEARNING_STARTS) % sync == 0:
                acting = {"actor": copy.deepcopy(ddpg.actor), "norm": copy.deepcopy(norm)}
            action = explore(obs)
        next_obs, reward, term, trunc, _ = env.step(scaler.to_env(action))
        cols = nstep.push(obs, action, reward, next_obs, term, trunc)
        if num_rows(cols):
            shard.add(cols)
        episode_obs.append(next_obs)
        obs = next_obs
        if term or trunc:
            norm.update(np.asarray(episode_obs, np.float64))  # as a worker: the episode's obs at its end
            episode += 1
            obs, _ = env.reset(seed=seed * 7919 + episode)
            episode_obs = [obs]
        if t > LEARNING_STARTS and t % every == 0:
            s = shard.sample(BATCH)
            batch = {k: s[k] for k in ("action", "reward", "done", "discount")}
            batch["obs"], batch["next_obs"] = normalised(s["obs"], norm), normalised(s["next_obs"], norm)
            _, td_abs = ddpg.update(batch, s["weights"], metrics=False)
            shard.update_priorities(s["indices"], s["uids"], td_abs)
        if t % EVAL_EVERY == 0:
            evals.append(
                (t, evaluate(lambda o: scaler.to_env(ddpg.act(normalised(np.asarray(o, np.float32), norm)))))
            )
    return evals


def parse_arm(arm: str) -> tuple[str, int, float, int]:
    """(changes, env steps per update, noise std, sync steps) of an arm name."""
    rest, _, sync = arm.partition("^")
    rest, _, noise = rest.partition("~")
    base, _, ratio = rest.partition("@")
    if not base.startswith("der") or not set(base[4:]) <= set("abcdef") or ratio not in ("", "256", "128"):
        raise SystemExit(f"unknown arm {arm!r} (see --help)")
    return base[4:], {"": 1, "256": 1, "128": 2}[ratio], float(noise) if noise else NOISE, int(sync or 0)


def summarize(directory: str, points: list[int]) -> None:
    runs: dict[str, dict[int, list]] = {}
    for f in glob.glob(os.path.join(directory, "*.json")):
        r = json.loads(Path(f).read_text())
        runs.setdefault(r["arm"], {})[r["seed"]] = r["evals"]
    print(
        "arm            "
        + " ".join(f"{p / 1000:>6g}k" for p in points)
        + "   (mean over seeds; per seed below)"
    )
    for arm in sorted(runs, key=lambda a: (a != "sb3", a != "der", len(a), a)):
        rows = [
            [dict((int(t), v) for t, v in ev).get(p, np.nan) for p in points]
            for _, ev in sorted(runs[arm].items())
        ]
        m = np.nanmean(np.array(rows), axis=0)
        print(f"{arm:14s} " + " ".join(f"{v:7.0f}" for v in m) + f"   n={len(rows)}")
        for (seed, _), row in zip(sorted(runs[arm].items()), rows, strict=True):
            print(f"  seed {seed:<7d}" + " ".join(f"{v:7.0f}" for v in row))


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0], epilog=__doc__,
                                 formatter_class=argparse.RawDescriptionHelpFormatter)  # fmt: skip
    ap.add_argument("arm", nargs="?")
    ap.add_argument("seed", nargs="?", type=int)
    ap.add_argument("--out", default="runs/ablate-learner")
    ap.add_argument("--summarize", metavar="DIR")
    ap.add_argument("--points", default="5000,10000,15000,20000")
    args = ap.parse_args()
    if args.summarize:
        summarize(args.summarize, [int(p) for p in args.points.split(",")])
        return
    if args.arm is None or args.seed is None:
        ap.error("give ARM and SEED, or --summarize DIR")
    t0 = time.monotonic()
    evals = run_sb3(args.seed) if args.arm == "sb3" else run_der(args.seed, *parse_arm(args.arm))
    os.makedirs(args.out, exist_ok=True)
    record = {
        "arm": args.arm, "seed": args.seed, "env": ENV_ID, "actor_lr": ACTOR_LR, "evals": evals,
        "wall_s": round(time.monotonic() - t0, 1),
    }  # fmt: skip
    Path(args.out, f"{args.arm}_s{args.seed}.json").write_text(json.dumps(record))
    print(json.dumps(record))


if __name__ == "__main__":
    main()
