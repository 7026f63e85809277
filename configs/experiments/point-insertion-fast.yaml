# DER on and off under the paper's four replay structures on point-insertion, 3 seeds: 24 runs, sized to
# run here (2 cores, one run at a time, about 2-3 min each).
#   der experiment configs/experiments/point-insertion-fast.yaml && der plot runs/experiments/point-insertion-fast
# The arms are compared per env step (issue 10): every run trains the same samples per env step
# (learner.replay_ratio, held by the shards' rate control whichever side is faster) for the same env-step
# budget, so neither arm gains from the scheduler of a shared machine.
base: ../point-insertion.yaml
set:
  - learner.replay_ratio=128
  - stop.success_rate=null
  - stop.env_steps=40000
  - stop.time_s=1800
grid:
  replay.structure: [none, one_shot_all, all_shots_all, one_shot_each]
  der.enabled: [true, false]
  seed: [0, 1, 2]
