# peg-in-hole (fast preset), structure none, DER on and off, 3 seeds: the paper's question on its own task,
# sized to run here (6 runs of at most 300,000 env steps, about 40 min each here).
#   der experiment configs/experiments/peg-in-hole-fast.yaml && der plot runs/experiments/peg-in-hole-fast
# The same trained samples per env step in both arms (learner.replay_ratio); a run stops at 0.9 success
# over its last 3 iterations' episodes (the window `der plot` smooths over, so a run that stops has passed
# 50% and 80% in the table too) or at its budget, and the table compares env steps to 50% and 80% success.
base: ../peg-in-hole-fast.yaml
set:
  - learner.replay_ratio=128
  - stop.env_steps=300000
  - stop.success_window=3
  - stop.time_s=3600  # above the env-step budget's ~40 min, so the budget binds, not the load
grid:
  replay.structure: [none]
  der.enabled: [true, false]
  seed: [0, 1, 2]
