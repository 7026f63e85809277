"""Synchronous single-process stand-in for a der run, to compare settings quickly (no Zenoh).

The same env, replay shard, n-step, DDPG and normaliser code as the services, but stepped in lock-step:
``steps_per_update`` env steps (spread over the config's workers, each with its Ape-X noise scale) per
learner update, weights handed to a worker every ``actor.weight_sync_steps`` of its steps, DER refreshes
every ``der.refresh_interval`` inserted transitions per shard. It stops when the last 30 episodes reach a
0.5 success rate (checked every 500 updates) or at ``max_updates``, and prints one RESULT line (JSON).

    python scripts/learning_sweep.py [config=configs/point-insertion.yaml] [seed=0] \
        [steps_per_update=4.6] [max_updates=20000] [section.key=value ...]

Used for the exploration-noise table in docs/experiments.md (6 seeds per setting, two at a time).
"""

import json
import sys
import time

import numpy as np
import torch

from services.actor.rollout import (
    GaussianNoise,
    NStepAccumulator,
    OUNoise,
    nstep_episode,
    per_worker_noise_scale,
)
from services.learner.ddpg import DDPG, DDPGConfig
from services.replay.buffer import ReplayShard
from shared.config import load_config
from shared.envs import make_env
from shared.nets import Actor
from shared.normalize import RunningMeanStd
from shared.spec import human_demos, run_spec

torch.set_num_threads(1)
args = dict(a.split("=", 1) for a in sys.argv[1:])
config = args.pop("config", "configs/point-insertion.yaml")
seed = int(args.pop("seed", 0))
spu = float(args.pop("steps_per_update", 4.6))
max_updates = int(args.pop("max_updates", 20000))
overrides = [f"{k}={v}" for k, v in args.items()]
cfg = load_config(config, overrides + [f"seed={seed}"])
spec = run_spec(cfg)
a, lc = cfg.actor, cfg.learner
rng = np.random.default_rng(seed)
shards = [
    ReplayShard.for_run(cfg, spec.obs_dim, spec.act_dim, k, seed=seed * 10 + k)
    for k in range(cfg.replay.num_shards)
]
demos = human_demos(cfg)
dcols = [nstep_episode(e["obs"], e["action"], e["reward"], e["terminated"], a.n_step, a.gamma) for e in demos]
for s in shards:
    s.load_human_demos(dcols)
dcfg = DDPGConfig(
    hidden=tuple(lc.hidden),
    actor_lr=lc.actor_lr,
    critic_lr=lc.critic_lr,
    target_update_samples=lc.target_update_samples,
    target_tau=lc.target_tau,
    actor_loss_coeff=lc.actor_loss_coeff,
)
ddpg = DDPG(spec.obs_dim, spec.act_dim, dcfg, seed=seed)
norm = RunningMeanStd(spec.obs_dim, clip=lc.obs_clip)
W = a.workers
envs = [make_env(cfg.env.id, **cfg.env.kwargs) for _ in range(W)]
noises = []
for i in range(W):
    sc = per_worker_noise_scale(a.noise_scale, i, W)
    noises.append(
        GaussianNoise(spec.act_dim, sc, rng=np.random.default_rng(seed * 100 + i))
        if a.noise_type == "gaussian"
        else OUNoise(spec.act_dim, a.ou_theta, a.ou_sigma, sc, rng=np.random.default_rng(seed * 100 + i))
    )
pols = [Actor(spec.obs_dim, spec.act_dim, tuple(lc.hidden)) for _ in range(W)]
pnorm = [None] * W
acc = [NStepAccumulator(a.n_step, a.gamma, spec.obs_dim, spec.act_dim) for _ in range(W)]
obs = [envs[i].reset(seed=seed * 7919 + i)[0] for i in range(W)]
eps_data = [{"obs": [obs[i]], "action": [], "reward": []} for i in range(W)]
steps = [0] * W
last_sync = [-(10**9)] * W
pool = []
inserted = [0] * len(shards)
last_ref = [0] * len(shards)
results = []  # (update, success)
total_steps = 0
updates = 0
debt = 0.0
t0 = time.time()
first_hit = None
while updates < max_updates:
    # env steps for this update
    debt += spu
    while debt >= 1:
        debt -= 1
        i = total_steps % W
        if steps[i] - last_sync[i] >= a.weight_sync_steps and updates > 0:
            pols[i].load_state_dict(ddpg.actor.state_dict())
            pnorm[i] = RunningMeanStd.from_dict(norm.to_dict())
            last_sync[i] = steps[i]
        o = np.asarray(obs[i], np.float32)
        if steps[i] < a.exploration_steps or pnorm[i] is None:
            act = rng.uniform(-1, 1, spec.act_dim).astype(np.float32)
        else:
            with torch.no_grad():
                act = pols[i](torch.from_numpy(pnorm[i].normalize(o)[None]))[0].numpy()
            act = np.clip(act + noises[i].sample(), -1, 1).astype(np.float32)
        no, r, te, tr, info = envs[i].step(act)
        steps[i] += 1
        total_steps += 1
        e = eps_data[i]
        e["obs"].append(no)
        e["action"].append(act)
        e["reward"].append(r)
        out = acc[i].push(o, act, r, no, te, tr)
        if out is not None and len(out["reward"]):
            k = rng.integers(len(shards))
            shards[k].add(out)
            inserted[k] += len(out["reward"])
        obs[i] = no
        if te or tr:
            norm.update(np.asarray(e["obs"], np.float64))
            succ = bool(info.get("is_success", False))
            results.append((updates, succ))
            if succ:
                pool.append(e)
            obs[i] = envs[i].reset(seed=seed * 7919 + 1000 + len(results))[0]
            eps_data[i] = {"obs": [obs[i]], "action": [], "reward": []}
            noises[i].reset()
    # DER refresh
    if cfg.der.enabled:
        for k, s in enumerate(shards):
            if inserted[k] - last_ref[k] >= cfg.der.refresh_interval and pool:
                last_ref[k] = inserted[k]
                ep = pool[rng.integers(len(pool))]
                s.add_demo_episode(
                    nstep_episode(
                        np.asarray(ep["obs"], np.float32),
                        np.asarray(ep["action"], np.float32),
                        np.asarray(ep["reward"], np.float32),
                        True,
                        a.n_step,
                        a.gamma,
                    )
                )
    if total_steps < lc.learning_starts:
        continue
    k = rng.integers(len(shards))
    b = shards[k].sample(lc.train_batch_size, rng=rng)
    cols = {c: b[c] for c in ("obs", "action", "reward", "next_obs", "done", "discount")}
    cols["obs"] = norm.normalize(cols["obs"])
    cols["next_obs"] = norm.normalize(cols["next_obs"])
    m, td = ddpg.update(cols, b["weights"])
    shards[k].update_priorities(b["indices"], b["uids"], td)
    updates += 1
    if updates % 500 == 0:
        recent = [s for (_, s) in results[-30:]]
        rate = float(np.mean(recent)) if recent else 0.0
        print(
            f"upd {updates} steps {total_steps} eps {len(results)} succ30 {rate:.2f} pool {len(pool)} "
            f"q {m['mean_q']:.2f} t {time.time() - t0:.0f}",
            flush=True,
        )
        if rate >= 0.5 and first_hit is None:
            first_hit = updates
            break
print(
    "RESULT",
    json.dumps(
        {
            "seed": seed,
            "first_hit": first_hit,
            "steps": total_steps,
            "overrides": overrides,
            "time": time.time() - t0,
        }
    ),
)
