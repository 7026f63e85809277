# Beyond the paper (its future work, issue 10): how DER's refresh rate and the number of replay buffers
# change learning on peg-in-hole (fast preset), structure none (no human demos, so the demo zones hold
# only the pool's successful episodes and the refresh is all DER does). One factor at a time around the
# defaults (2 shards; each shard pulls a pool episode into its zone every 1,000 transitions inserted into
# it): refresh intervals 250 / 1,000 / 4,000 at 2 shards, and 1 / 4 shards at 1,000 (the same pool
# episodes per env step over all shards): 5 settings x 3 seeds = 15 runs of at most 300,000 env steps (20-41
# min each here, one at a time). The replay capacity is the same in every run (200,000 transitions
# over all shards). The settings and stop rules are peg-in-hole-fast.yaml's, so its DER arm is this grid's
# (2 shards, 1,000) setting: --reuse copies those 3 runs instead of running them again.
#   der experiment configs/experiments/peg-in-hole-study.yaml --reuse docs/results/peg-in-hole-fast
#   der plot runs/experiments/peg-in-hole-study --rows replay.num_shards --lines der.refresh_interval \
#       --one-factor   # also results_factors.png: each key at the other's default, against the default
# As in the other grids: the same trained samples per env step (learner.replay_ratio) in every run, a fixed
# env-step budget, and a run stops at 0.9 success over its last 3 iterations' episodes.
base: ../peg-in-hole-fast.yaml
set:
  - replay.structure=none
  - der.enabled=true
  - learner.replay_ratio=128
  - stop.env_steps=300000
  - stop.success_window=3
  - stop.time_s=3600  # a guard only: the env-step budget is what binds
grid:
  - replay.num_shards: [2]
    der.refresh_interval: [250, 1000, 4000]
    seed: [0, 1, 2]
  - replay.num_shards: [1, 4]
    der.refresh_interval: [1000]
    seed: [0, 1, 2]
