"""Replay shard speed: our ReplayShard (services/replay/buffer.py over sumtree.py) against cpprb 11.0.0's
PrioritizedReplayBuffer, side by side in one process.

Both hold 333,333 slots (the paper's 2M over 6 shards) of the same six float32 columns (obs 13, action
6, reward, next_obs 13, done, discount), alpha 0.5, eps 1e-6, beta 0.4. Ours has a 3,333-slot DER zone;
both are filled with the same rows (3,333 demo rows, then 33 chunks of 10,000) and then given the same
random priority per slot, so that timing starts from the state of a trained buffer (all leaves at the
max priority would make inserts cheaper for both: their tree walks stop at the first parent whose
value did not change).

Figures, each the median over ROUNDS rounds taken in turn with cpprb's:
- replay_add50: add() of a 50-transition fragment (transitions/s); the rounds stay within one pass of
  the ring, so every insert overwrites a slot with a random priority;
- replay_sample512: sample(512) (calls/s);
- replay_update512: update_priorities of 512 random slots with fresh priorities (calls/s; index and
  priority pools of coprime lengths, so no call repeats the values a slot already holds);
- replay_sample_update512: sample(512) then update_priorities on the sampled slots (iterations/s).
What each side does per call (docs/benchmarks.md): ours also returns uids, sources and probabilities,
checks every priority update against the slot's uid and rejects NaN / inf / negative priorities and
out-of-range indices; cpprb validates none of that (an out-of-range index writes past its tree).
"""

from __future__ import annotations

import itertools
import os
import subprocess
import sys
import tempfile
from pathlib import Path

import numpy as np
from timing import interleaved_median_rates

from services.replay.buffer import ReplayShard
from shared.protocol.transitions import COLUMNS, random_columns

CAPACITY, ZONE, OBS, ACT = 333_333, 3333, 13, 6
BATCH, FRAG, CHUNK = 512, 50, 10_000
ALPHA, BETA, EPS = 0.5, 0.4, 1e-6
ROUNDS = 7
ADD_REPS = 800  # (ROUNDS + 0.1) * ADD_REPS * FRAG = 284,000 < 330,000 agent slots: one pass of the ring
CPPRB_ENV = {
    "obs": {"shape": OBS},
    "act": {"shape": ACT},
    "rew": {},
    "next_obs": {"shape": OBS},
    "done": {},
    "discount": {},
}
CPPRB_NAMES = dict(zip(COLUMNS, CPPRB_ENV, strict=True))  # obs->obs, action->act, reward->rew, ...


def _columns(rng: np.random.Generator, n: int) -> dict[str, np.ndarray]:
    return random_columns(rng, OBS, ACT, n)


def _as_cpprb(cols: dict[str, np.ndarray]) -> dict[str, np.ndarray]:
    return {CPPRB_NAMES[k]: v.reshape(v.shape[0], -1) for k, v in cols.items()}


def _ours(chunks: list[dict[str, np.ndarray]], zone_rows: dict[str, np.ndarray]) -> ReplayShard:
    shard = ReplayShard(
        capacity=CAPACITY, obs_dim=OBS, act_dim=ACT, demo_capacity=ZONE, der_enabled=True,
        alpha=ALPHA, beta=BETA, eps=EPS, seed=0,
    )  # fmt: skip
    shard.add_demo_episode(zone_rows)
    for c in chunks:
        shard.add(c)
    assert shard.size == CAPACITY
    return shard


def _cpprb(chunks: list[dict[str, np.ndarray]], zone_rows: dict[str, np.ndarray]):
    from cpprb import PrioritizedReplayBuffer

    rb = PrioritizedReplayBuffer(CAPACITY, CPPRB_ENV, alpha=ALPHA, eps=EPS)
    rb.add(**_as_cpprb(zone_rows))
    for c in chunks:
        rb.add(**_as_cpprb(c))
    assert rb.get_stored_size() == CAPACITY
    return rb


_JIT_PROBE = """
import time
t0 = time.perf_counter()
import numpy as np
from services.replay.buffer import ReplayShard
from shared.protocol.transitions import empty_columns
t1 = time.perf_counter()
s = ReplayShard(capacity=1000, obs_dim=3, act_dim=2, demo_capacity=10, der_enabled=True, seed=0)
s.add_demo_episode(empty_columns(3, 2, 5))
s.add(empty_columns(3, 2, 50))
b = s.sample(32)
s.update_priorities(b["indices"], b["uids"], np.ones(32, np.float32))
print(f"{t1 - t0:.2f} {time.perf_counter() - t1:.2f}")
"""


def jit_first_use() -> str:
    """A fresh process's import time and first add/sample/update: compiled cold, then from the cache."""
    root = Path(__file__).resolve().parents[1]
    with tempfile.TemporaryDirectory() as cache:
        env = {**os.environ, "NUMBA_CACHE_DIR": cache}  # an empty cache dir, consulted first by numba
        runs = [
            subprocess.run(
                [sys.executable, "-c", _JIT_PROBE], env=env, cwd=root, capture_output=True, text=True,
                check=True,
            ).stdout.split()
            for _ in range(2)
        ]  # fmt: skip
    (imp_cold, first_cold), (imp_warm, first_warm) = runs
    return (
        f"jit: import {imp_cold} s, first add/sample/update {first_cold} s compiling (empty cache); "
        f"import {imp_warm} s, first calls {first_warm} s from the on-disk cache"
    )


def main() -> None:
    print(jit_first_use(), flush=True)
    rng = np.random.default_rng(0)
    zone_rows = _columns(rng, ZONE)
    chunks = [_columns(rng, CHUNK) for _ in range((CAPACITY - ZONE) // CHUNK)]
    try:
        rb = _cpprb(chunks, zone_rows)
    except ImportError:
        rb = None
        print("cpprb is not installed (pip install -e '.[bench]' brings cpprb==11.0.0): our figures only")
    shard = _ours(chunks, zone_rows)
    del chunks

    # The same random priority on every slot of both (slot i holds the same row in both).
    slots = np.arange(CAPACITY)
    start = rng.random(CAPACITY).astype(np.float32)
    shard.update_priorities(slots, shard.uid, start)
    if rb is not None:
        rb.update_priorities(slots, start)

    idx_pool = rng.integers(0, CAPACITY, size=(257, BATCH))
    uid_pool = shard.uid[idx_pool]  # no insert happens before the add figure, so these stay live
    prio_pool = rng.random((251, BATCH)).astype(np.float32)  # 251, 257 coprime: 64,507 calls per cycle
    frag = _columns(rng, FRAG)
    cp_frag = _as_cpprb(frag)

    def cycler(n: int):
        it = itertools.cycle(range(n))
        return lambda: next(it)

    ours_i, ours_p, base_i, base_p, ours_sp, base_sp = (cycler(n) for n in (257, 251, 257, 251, 251, 251))

    def ours_update() -> None:
        i = ours_i()
        shard.update_priorities(idx_pool[i], uid_pool[i], prio_pool[ours_p()])

    def ours_sample_update() -> None:
        s = shard.sample(BATCH)
        shard.update_priorities(s["indices"], s["uids"], prio_pool[ours_sp()])

    figures = [  # name, unit, reps, ours, cpprb, transitions per call
        ("replay_sample512", "calls/s", 300, lambda: shard.sample(BATCH), None, 1),
        ("replay_update512", "calls/s", 2000, ours_update, None, 1),
        ("replay_sample_update512", "iterations/s", 300, ours_sample_update, None, 1),
        ("replay_add50", "transitions/s", ADD_REPS, lambda: shard.add(frag), None, FRAG),
    ]
    if rb is not None:

        def base_update() -> None:
            rb.update_priorities(idx_pool[base_i()], prio_pool[base_p()])

        def base_sample_update() -> None:
            s = rb.sample(BATCH, beta=BETA)
            rb.update_priorities(s["indexes"], prio_pool[base_sp()])

        baselines = {
            "replay_sample512": lambda: rb.sample(BATCH, beta=BETA),
            "replay_update512": base_update,
            "replay_sample_update512": base_sample_update,
            "replay_add50": lambda: rb.add(**cp_frag),
        }
        figures = [(n, u, r, o, baselines[n], t) for n, u, r, o, _, t in figures]

    results = []
    for name, unit, reps, ours, base, per_call in figures:
        fns = {"ours": ours} if base is None else {"ours": ours, "cpprb": base}
        rates = interleaved_median_rates(fns, reps, ROUNDS, warmup=reps // 10)
        results.append((name, unit, {k: v * per_call for k, v in rates.items()}))
    for name, unit, r in results:
        if "cpprb" in r:
            print(f"bench {name}: ours={r['ours']:.0f} baseline={r['cpprb']:.0f} "
                  f"ratio={r['ours'] / r['cpprb']:.2f} unit={unit}")  # fmt: skip
        else:
            print(f"{name} (ours only): {r['ours']:.0f} {unit}")


if __name__ == "__main__":
    main()
