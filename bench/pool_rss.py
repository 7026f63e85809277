"""The success pool's resident memory once it is full: is the soak's slow rise a leak?

The pool's own handler (services/pool/service.py, no transport: what is measured is the pool's memory)
takes successful episodes from two senders, as a soak's two workers send them, into a pool capped at
`pool.capacity_episodes`, with a durable checkpoint every --checkpoint-every episodes. Every 2,000
episodes it prints VmRSS, Python's traced allocations (with --trace) and the de-duplication window's
size (the last 4,096 seqs per sender: it fills long after the episode cap does). The figure compares
the RSS at the end with the RSS once both the store and the window were full:

    bench pool_rss_after_full: ours=<RSS at the end> baseline=<RSS when full> ratio=<end/full> unit=MiB

A ratio of 1.00 is flat. Run by hand: `python bench/pool_rss.py [--episodes N] [--trace]`.

`--wire` does the same over Zenoh, against a PoolService in its own process: two AckedSenders send the
episodes (64 unacknowledged each), every episode is followed by a stats query (the learner polls every
2 s), every 50th by a refresh query (what a shard's DER refresh asks), and the pool checkpoints every
0.5 s (`persist.checkpoint_every_s`). The pool process's anonymous RSS is the figure there
(`pool_rss_wire_after_full`; baseline: at 10,000 episodes, once the store and the window are full).
"""

from __future__ import annotations

import argparse
import gc
import multiprocessing as mp
import os
import shutil
import tempfile
import threading
import time
import tracemalloc
from typing import Any

import numpy as np
from timing import free_port, join_or_terminate, local_stop, quiet_logs

from services.pool.service import PoolService
from shared.config import load_config
from shared.protocol.messages import EpisodeRecord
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


def serve_pool(config: str, overrides: list[str], stop: Any) -> None:
    """A PoolService in this (spawned) process until `stop` is set."""
    quiet_logs()
    cfg = load_config(config, overrides)
    PoolService(cfg, run_spec(cfg)).run(local_stop(stop))


def anon_mib(pid: int) -> float:
    with open(f"/proc/{pid}/status") as f:
        for line in f:
            if line.startswith("RssAnon"):
                return int(line.split()[1]) / 1024
    raise RuntimeError(f"no RssAnon in /proc/{pid}/status")


def wire(args: argparse.Namespace) -> None:
    from shared.bus.delivery import AckedSender
    from shared.bus.session import open_session, payload_bytes
    from shared.protocol.keys import Keys
    from shared.protocol.messages import EpisodeRequest, StatsRequest

    out = tempfile.mkdtemp(prefix="der-pool-rss-wire-")
    ov = [f"run_id=poolrss{os.getpid()}", f"bus.hub=tcp/127.0.0.1:{free_port()}", f"out_dir={out}",
          "persist.checkpoint_every_s=0.5"]  # fmt: skip
    cfg = load_config(args.config, ov)
    keys, spec = Keys(cfg.run_id), run_spec(cfg)
    session = open_session(cfg.bus)
    ctx = mp.get_context("spawn")
    stop = ctx.Event()
    proc = ctx.Process(target=serve_pool, args=(args.config, ov, stop), name="pool")
    proc.start()
    senders: list[AckedSender] = []
    tokens: list[Any] = []
    try:
        deadline = time.monotonic() + 120
        while not any(
            r.ok is not None for r in session.liveliness().get(keys.alive("pool", "0"), timeout=1.0)
        ):
            if time.monotonic() > deadline or proc.exitcode is not None:
                raise RuntimeError("the pool did not start")
            time.sleep(0.2)
        senders = [AckedSender(session, name, keys, timeout_s=5.0, max_unacked=64, max_attempts=5)
                   for name, _ in SENDERS]  # fmt: skip
        # The pool takes episodes only from workers of the run: the senders hold worker tokens.
        tokens = [session.liveliness().declare_token(keys.alive("worker", name)) for name, _ in SENDERS]
        never, rng, full = threading.Event(), np.random.default_rng(0), None
        stats_req, sample_req = StatsRequest().encode(), EpisodeRequest().encode()
        for i in range(1, args.episodes + 1):
            s = senders[i % 2]
            s.wait_capacity(never)
            seq = s.next_seq()
            payload = episode(rng, spec.obs_dim, spec.act_dim, spec.max_episode_steps, s.sender_id,
                              s.incarnation, seq)  # fmt: skip
            s.send(seq, payload, keys.pool_episodes)
            s.poll()
            queries = [(keys.stats("pool", "0"), stats_req)] + (
                [(keys.pool_sample, sample_req)] if i % 50 == 0 else []
            )
            for key, req in queries:
                for r in session.get(key, payload=req, timeout=5.0):
                    if r.ok is not None:
                        payload_bytes(r.ok)
            if i % REPORT_EVERY == 0:
                print(f"# {i:6d} episodes: pool process RssAnon {anon_mib(proc.pid):.1f} MiB", flush=True)
                if i == 10_000:
                    full = anon_mib(proc.pid)
        for s in senders:
            if not s.flush(30.0) or s.counts["dropped"] or s.counts["rejected"]:
                raise RuntimeError(f"{s.sender_id}: {s.counts}")
        end = anon_mib(proc.pid)
    finally:
        for t in tokens:
            t.undeclare()
        for s in senders:
            s.close()
        stop.set()
        join_or_terminate([proc])
        session.close()
        shutil.rmtree(out, ignore_errors=True)
    if full is None:
        raise SystemExit("--wire needs --episodes >= 10000")
    print(
        f"bench pool_rss_wire_after_full: ours={end:.1f} baseline={full:.1f} ratio={end / full:.3f} unit=MiB"
    )


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--episodes", type=int, default=30_000)
    ap.add_argument("--checkpoint-every", type=int, default=250, help="episodes between checkpoints")
    ap.add_argument("--config", default="configs/point-insertion.yaml")
    ap.add_argument("--trace", action="store_true", help="also Python's traced allocations (slower)")
    ap.add_argument("--wire", action="store_true", help="over Zenoh, against a PoolService process")
    args = ap.parse_args()
    if args.wire:
        wire(args)
        return
    quiet_logs()
    cfg = load_config(args.config, [f"out_dir={tempfile.mkdtemp(prefix='der-pool-rss-')}"])
    spec = run_spec(cfg)
    svc = PoolService(cfg, spec)
    svc.ack = lambda *a, **k: None  # type: ignore[method-assign]  # no transport here
    for name, _ in SENDERS:  # as though their worker tokens had been seen
        svc.workers.add(name)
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
