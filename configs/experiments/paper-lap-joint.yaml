# The paper's Fig. 4: lap joint, its four replay structures, DER on and off, 3 seeds (24 runs) with the
# paper's settings (configs/lap-joint.yaml: 256x256 nets, 30 workers). For bigger machines.
#   der experiment configs/experiments/paper-lap-joint.yaml --parallel 2
base: ../lap-joint.yaml
set:
  - learner.replay_ratio=256
grid:
  replay.structure: [none, one_shot_all, all_shots_all, one_shot_each]
  der.enabled: [true, false]
  seed: [0, 1, 2]
