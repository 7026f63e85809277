# point-insertion: the fast analytic stand-in for peg-in-hole, sized to train on 2 cores in minutes.
env:
  id: point-insertion
  kwargs:
    # The paper's R = 1000 swamps the dense -d term (about 0.05 a step) and destabilises the critic of
    # this short-episode stand-in; R = 10 keeps success dominant and learns reliably (see docs/experiments.md).
    success_reward: 10.0
replay:
  num_shards: 2
  capacity_total: 200000
  # All six scripted demos in every shard: with only one, about one run in two found no success in
  # 80k steps on 2 cores (docs/experiments.md).
  structure: all_shots_all
der:
  enabled: true
  refresh_interval: 1000
actor:
  workers: 2
  # Ape-X gives worker i of N the scale 0.4^(1+7i/(N-1)): with 2 workers, worker 0 explores with
  # Gaussian std 0.8 and worker 1 (std 0.0013) acts almost greedily. Independent Gaussian noise found the
  # millimetre entry more reliably here than OU, and std 0.8 about twice as fast as 0.2
  # (docs/experiments.md); the paper's OU is the default.
  noise_type: gaussian
  noise_scale: 2.0
  exploration_steps: 2000
  max_steps_per_s: 150
learner:
  train_batch_size: 256
  learning_starts: 2000
  # Hard target copies every 20,000 trained samples, as this config was measured with: here they reached
  # 0.9 in 29k env steps (mean of 3 seeds) against 45k with der's default Polyak averaging
  # (docs/experiments.md).
  target_tau: null
  target_update_samples: 20000
  min_iter_time_s: 10
stop:
  success_rate: 0.9
  time_s: 600
