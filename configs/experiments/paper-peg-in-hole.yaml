# The paper's Fig. 3: peg-in-hole, its four replay structures, DER on and off, 3 seeds (24 runs) with the
# paper's settings (configs/peg-in-hole.yaml: 6 shards of 333,333, 5 workers, batch 512, the paper
# preset). For bigger machines: each run is hours on 2 cores.
#   der experiment configs/experiments/paper-peg-in-hole.yaml --parallel 2
# learner.replay_ratio holds the same trained samples per env step in every arm (the paper's Ape-X
# trained as fast as it could, which on a shared machine measures the scheduler; issue 10).
base: ../peg-in-hole.yaml
set:
  - learner.replay_ratio=256
grid:
  replay.structure: [none, one_shot_all, all_shots_all, one_shot_each]
  der.enabled: [true, false]
  seed: [0, 1, 2]
