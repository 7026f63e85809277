# peg-in-hole with the paper's hyperparameters (appendix, FACTS.md): paper preset (1/250 s, 4,000 steps),
# 64x64 nets, 5 workers, 6 shards of 333,333, train batch 512, learning starts 50,000, OU noise 0.1,
# hard target update every 50,000 samples, 20 s iterations. Meant for a many-core machine.
env:
  id: peg-in-hole
  kwargs:
    preset: paper
demos:
  source: files
  path: demos/peg-in-hole
replay:
  num_shards: 6
  capacity_total: 2000000
  structure: all_shots_all
der:
  enabled: true
  refresh_interval: 5000
actor:
  workers: 5
  noise_type: ou
  noise_scale: 0.1
learner:
  hidden: [64, 64]
  train_batch_size: 512
  learning_starts: 50000
  # The paper's Ape-X DDPG: hard target copies every 50,000 trained samples (der's default averages
  # the targets every update, tau 0.005; docs/experiments.md).
  target_tau: null
  target_update_samples: 50000
  min_iter_time_s: 20
stop:
  success_rate: 0.9
