# lap-joint (fast preset) on two structures with human demos, DER on and off, 3 seeds: 12 runs of at
# most 300,000 env steps.
#   der experiment configs/experiments/lap-joint-fast.yaml && der plot runs/experiments/lap-joint-fast
# Same rules as peg-in-hole-fast.yaml: equal trained samples per env step, a stop at 0.9 success over the
# last 3 iterations' episodes (der plot's window) or at the budget.
# The structures: all_shots_all (every shard holds all six demos) and one_shot_each (each shard its own
# one), the two where DER has human demos to replace with the pool's successes; peg-in-hole-fast covers
# structure none. all_shots_all first: it is the one expected to stop earliest.
# The base config's 256x256 nets train about 2.4x slower per update than peg-in-hole's 64x64 here, so a
# run to the full budget takes about an hour: the time cap is set past that, as a guard only.
base: ../lap-joint-fast.yaml
set:
  - learner.replay_ratio=128
  - stop.env_steps=300000
  - stop.success_window=3
  - stop.time_s=7200  # a guard only: the env-step budget is what binds
grid:
  replay.structure: [all_shots_all, one_shot_each]
  der.enabled: [true, false]
  seed: [0, 1, 2]
