# lap-joint (fast preset) on two structures, DER on and off, 3 seeds: 12 runs of at most 30 min each.
#   der experiment configs/experiments/lap-joint-fast.yaml && der plot runs/experiments/lap-joint-fast
base: ../lap-joint-fast.yaml
set:
  - learner.replay_ratio=128
  - stop.env_steps=300000
grid:
  replay.structure: [none, all_shots_all]
  der.enabled: [true, false]
  seed: [0, 1, 2]
