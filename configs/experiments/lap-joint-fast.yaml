# lap-joint (fast preset) on two structures, DER on and off, 3 seeds: 12 runs of at most 300,000 env steps.
#   der experiment configs/experiments/lap-joint-fast.yaml && der plot runs/experiments/lap-joint-fast
# Same rules as peg-in-hole-fast.yaml: equal trained samples per env step, a stop at 0.9 success over the
# last 3 iterations' episodes (der plot's window) or at the budget.
base: ../lap-joint-fast.yaml
set:
  - learner.replay_ratio=128
  - stop.env_steps=300000
  - stop.success_window=3
  - stop.time_s=3600  # a guard only: the env-step budget is what binds
grid:
  replay.structure: [none, all_shots_all]
  der.enabled: [true, false]
  seed: [0, 1, 2]
