"""Replay shard speed: our sum-tree shard against a naive numpy baseline, in the same run.

Baseline: proportional sampling with np.random.choice over the full priority array (O(N) per
sample), the simplest correct PER. Figures: sample(512)+update_priorities(512) iterations per second
on a 333,333-slot shard (the paper's 2M / 6), and insert throughput in fragments of 50.
"""

from __future__ import annotations

import numpy as np
from timing import median_rate

from services.replay.buffer import ReplayShard
from shared.transitions import empty_columns

CAPACITY, OBS, ACT, BATCH = 333_333, 13, 6, 512


def _fill(shard: ReplayShard, rng: np.random.Generator) -> None:
    cols = empty_columns(OBS, ACT, 10_000)
    for k in cols:
        cols[k][:] = rng.standard_normal(cols[k].shape)
    while shard.size < CAPACITY - shard.stats()["zone_capacity"]:
        shard.add(cols)


def main() -> None:
    rng = np.random.default_rng(0)
    shard = ReplayShard(
        capacity=CAPACITY, obs_dim=OBS, act_dim=ACT, demo_capacity=3333, der_enabled=True, seed=0
    )
    _fill(shard, rng)

    def ours() -> None:
        s = shard.sample(BATCH)
        shard.update_priorities(s["indices"], s["uids"], rng.random(BATCH).astype(np.float32))

    prio = rng.random(CAPACITY)

    def naive() -> None:
        p = prio**0.5
        idx = rng.choice(CAPACITY, size=BATCH, p=p / p.sum())
        prio[idx] = rng.random(BATCH)

    ours_rate = median_rate(ours, 200)
    base_rate = median_rate(naive, 20)
    print(f"bench replay_sample_update: ours={ours_rate:.0f} baseline={base_rate:.0f} "
          f"ratio={ours_rate / base_rate:.2f} unit=iterations/s")  # fmt: skip

    frag = empty_columns(OBS, ACT, 50)
    ring = empty_columns(OBS, ACT, CAPACITY)
    pos = [0]

    def naive_insert() -> None:
        # Baseline: storage only, a plain numpy ring of the six columns (no priorities, uids, sources).
        i = pos[0]
        for k, v in frag.items():
            ring[k][i : i + 50] = v
        pos[0] = (i + 50) % (CAPACITY - 50)

    ours_ins = median_rate(lambda: shard.add(frag), 2000) * 50
    base_ins = median_rate(naive_insert, 2000) * 50
    print(f"bench replay_insert: ours={ours_ins:.0f} baseline={base_ins:.0f} "
          f"ratio={ours_ins / base_ins:.3f} unit=transitions/s")  # fmt: skip


if __name__ == "__main__":
    main()
