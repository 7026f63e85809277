run_id: actor.workers-30_actor.max-steps-per-s-10_seed-0
seed: 0
out_dir: runs/experiments/many-workers
env:
  id: point-insertion
  kwargs:
    success_reward: 10.0
  success: auto
  return_threshold: null
replay:
  num_shards: 2
  capacity_total: 200000
  alpha: 0.5
  beta: 0.4
  eps: 1.0e-06
  demo_fraction: 0.01
  structure: all_shots_all
  protect_human_demos: false
  demo_priority: td
  demo_priority_bonus: 1.0
  samples_per_insert: null
  prefetch: true
  rate_tolerance: null
demos:
  source: scripted
  count: 6
  seed: 12345
  path: null
der:
  enabled: true
  refresh_interval: 1000
  refresh_interval_s: null
pool:
  capacity_episodes: 1000
  capacity_transitions: 1000000
  capacity_bytes: 1073741824
persist:
  enabled: true
  checkpoint_every_s: 300.0
  checkpoint_wal_bytes: 134217728
  keep: 2
  wal_fsync_s: 1.0
actor:
  workers: 30
  sample_batch_size: 50
  n_step: 3
  gamma: 0.99
  weight_sync_steps: 800
  weight_sync_s: 30.0
  noise_scale: 2.0
  noise_type: gaussian
  ou_theta: 0.15
  ou_sigma: 0.2
  exploration_steps: 2000
  max_steps_per_s: 10.0
  envs_per_process: 1
  start_method: spawn
  nice: 19
  ack_timeout_s: 2.0
  max_unacked: 64
  max_attempts: 5
learner:
  algorithm: ddpg
  hidden:
  - 64
  - 64
  actor_lr: 0.001
  critic_lr: 0.001
  actor_loss_coeff: 0.1
  critic_loss_coeff: 1.0
  huber_delta: 1.0
  critic_loss: huber
  target_update_samples: 20000
  target_tau: null
  policy_delay: 2
  target_noise: 0.2
  target_noise_clip: 0.5
  init_alpha: 1.0
  learn_alpha: true
  alpha_lr: null
  target_entropy: null
  l2_reg: 1.0e-06
  train_batch_size: 256
  learning_starts: 2000
  requests_in_flight: 2
  sample_timeout_s: 2.0
  replay_ratio: 128.0
  max_replay_ratio: null
  min_iter_time_s: 10.0
  publish_every_updates: 20
  checkpoint_every_iters: 10
  obs_norm: true
  obs_norm_freeze_steps: null
  obs_clip: 5.0
  torch_threads: 1
  tensorboard: true
stop:
  success_rate: 0.8
  min_episodes: 10
  success_window: 1
  iterations: null
  time_s: 900.0
  env_steps: 60000
  no_shard_s: 300.0
bus:
  mode: peer
  hub: tcp/127.0.0.1:52749
  listen: []
  connect: []
  multicast: false
  lease_ms: 3000
  max_payload_bytes: 67108864
  inbox_max_bytes: 268435456
  security:
    tls: false
    certs_dir: certs
    ca: null
    cert: null
    key: null
    verify_names: false
    usrpwd_file: null
    acl: null
    acl_file: null
    connect_timeout_s: 10.0
debug:
  integrity: false
