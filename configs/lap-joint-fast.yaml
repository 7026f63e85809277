# lap-joint, sized for 2 cores: the fast preset (0.1 s decisions, 300 per episode), 2 shards, 2 workers,
# the paper's 256x256 nets. The six shipped demos (demos/lap-joint/, fast preset) in every shard.
env:
  id: lap-joint
  kwargs:
    preset: fast
demos:
  source: files
  path: demos/lap-joint
replay:
  num_shards: 2
  capacity_total: 200000
  structure: all_shots_all
der:
  enabled: true
  refresh_interval: 1000
actor:
  workers: 2
  noise_type: gaussian
  noise_scale: 2.0
  exploration_steps: 2000
  max_steps_per_s: 100
learner:
  hidden: [256, 256]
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
