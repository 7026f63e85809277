# peg-in-hole, sized for 2 cores: the fast preset (0.1 s decisions, 200 per episode), 2 shards, 2 workers.
# The six shipped demos (demos/peg-in-hole/, fast preset) in every shard.
env:
  id: peg-in-hole
  kwargs:
    preset: fast
demos:
  source: files
  path: demos/peg-in-hole
replay:
  num_shards: 2
  capacity_total: 200000
  structure: all_shots_all
der:
  enabled: true
  refresh_interval: 1000
actor:
  workers: 2
  # As in point-insertion: Gaussian exploration, worker 0 with std 0.8, worker 1 nearly greedy.
  noise_type: gaussian
  noise_scale: 2.0
  exploration_steps: 2000
  # About 300 decisions/s per worker unpaced; pacing leaves the learner a core.
  max_steps_per_s: 100
learner:
  train_batch_size: 256
  learning_starts: 2000
  # Hard target copies every 20,000 trained samples, as this config was measured with (der's default
  # averages the targets every update, tau 0.005; docs/experiments.md).
  target_tau: null
  target_update_samples: 20000
  min_iter_time_s: 20
stop:
  success_rate: 0.9
  time_s: 1800
