"""The success pool's resident memory once it is full: is the soak's slow rise a leak?

The pool's own handler (services/pool/service.py, no transport: what is measured is the pool's memory)
takes successful episodes from two senders, as a soak's two workers send them, into a pool capped at
`pool.capacity_episodes`, with a durable checkpoint every --checkpoint-every episodes. Every 2,000
episodes it prints VmRSS, Python's traced allocations (with --trace) and the de-duplication window's
size (the last 4,096 seqs per sender: it fills long after the episode cap does). The figure compares
the RSS at the end with the RSS once both the store and the window were full:

    bench pool_rss_after_full: ours=<RSS at the end> baseline=<RSS when full> ratio=<end/full> unit=MiB

A ratio of 1.00 is flat. Run by hand: `python bench/pool_rss.py [--episodes N] [--trace]`.
"""

from __future__ import annotations

import argparse
import gc
import tempfile
import tracemalloc

import numpy as np
from timing import quiet_logs

from services.pool.service import PoolService
from shared.config import load_config
from shared.messages import EpisodeRecord
from shared.spec import run_spec

SENDERS = (("actor-0.w0", "0123456789abcdef"), ("actor-0.w1", "fedcba9876543210"))
REPORT_EVERY = 2000


def rss_mib() -> float:
    with open("/proc/self/status") as f:
        for line in f:
            if line.startswith("VmRSS"):
                return int(line.split()[1]) / 1024
    raise RuntimeError("no VmRSS in /proc/self/status")


def episode(rng: np.random.Generator, obs_dim: int, act_dim: int, max_steps: int, sender: str,
            incarnation: str, seq: int) -> bytes:  # fmt: skip
    steps = int(rng.integers(max_steps // 5, max_steps))
    return EpisodeRecord(
        sender=sender, incarnation=incarnation, seq=seq, actor_id="actor-0", worker=0, episode_id=seq,
        policy_version=1, seed=seq, obs=rng.standard_normal((steps + 1, obs_dim)).astype(np.float32),
        action=rng.uniform(-1, 1, (steps, act_dim)).astype(np.float32),
        reward=rng.standard_normal(steps).astype(np.float32), terminated=True, truncated=False, success=True,
    ).encode()  # fmt: skip


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--episodes", type=int, default=30_000)
    ap.add_argument("--checkpoint-every", type=int, default=250, help="episodes between checkpoints")
    ap.add_argument("--config", default="configs/point-insertion.yaml")
    ap.add_argument("--trace", action="store_true", help="also Python's traced allocations (slower)")
    args = ap.parse_args()
    quiet_logs()
    cfg = load_config(args.config, [f"out_dir={tempfile.mkdtemp(prefix='der-pool-rss-')}"])
    spec = run_spec(cfg)
    svc = PoolService(cfg, spec)
    svc.ack = lambda *a, **k: None  # type: ignore[method-assign]  # no transport here
    assert svc.durable is not None, "persist.enabled must be on (it is by default)"
    rng = np.random.default_rng(0)
    if args.trace:
        tracemalloc.start()
    window = svc.dedup._per_sender * len(SENDERS)
    full_rss = None
    print(f"# pool capacity {cfg.pool.capacity_episodes} episodes; de-duplication window {window} seqs")
    for i in range(1, args.episodes + 1):
        sender, inc = SENDERS[i % 2]
        svc.on_episode(
            episode(rng, spec.obs_dim, spec.act_dim, spec.max_episode_steps, sender, inc, i // 2 + 1)
        )
        if i % args.checkpoint_every == 0:
            svc.durable.checkpoint(wait=True)
        if i % REPORT_EVERY == 0:
            gc.collect()
            seqs = sum(len(order) for _, order in svc.dedup._seen.values())
            traced = f", traced {tracemalloc.get_traced_memory()[0] / 2**20:.2f} MiB" if args.trace else ""
            print(f"# {i:6d} episodes: RSS {rss_mib():.1f} MiB{traced}; pool {len(svc.store)} episodes, "
                  f"window {seqs} seqs", flush=True)  # fmt: skip
            if full_rss is None and seqs >= window and len(svc.store) >= cfg.pool.capacity_episodes:
                full_rss = rss_mib()
    end = rss_mib()
    if full_rss is None:
        raise SystemExit(f"the pool and its window were not full after {args.episodes} episodes")
    print(
        f"bench pool_rss_after_full: ours={end:.1f} baseline={full_rss:.1f} "
        f"ratio={end / full_rss:.3f} unit=MiB"
    )


if __name__ == "__main__":
    main()
