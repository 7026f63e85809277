# Any gymnasium env with 1-D Box spaces (the config for "bring your own env"), sized for 2 cores.
# Pick the env and how success is decided on the command line, e.g.
#   der run configs/gymnasium.yaml --set env.id=MountainCarContinuous-v0 --set env.success=terminated
# No human demos by default (most envs have no demonstrator; DER still feeds the zones with the agents'
# own successes). With demos of the env (der demo record --policy, der demo import):
#   --set replay.structure=all_shots_all --set demos.source=files --set demos.path=demos/<env>
env:
  id: Pendulum-v1
  # Pendulum never terminates: an episode (200 steps) that keeps the pole up most of the time scores
  # above -200; a random policy scores about -1,200.
  success: return_threshold
  return_threshold: -200
replay:
  num_shards: 2
  capacity_total: 200000
  structure: none
der:
  enabled: true
  refresh_interval: 1000
demos:
  count: 6
actor:
  workers: 2
  # Gaussian exploration: worker 0 with std 0.1 in [-1, 1] policy units (SB3's usual), worker 1 nearly
  # greedy (Ape-X's 0.4^(1+7i/(N-1))); with one worker, std 0.1. Point-insertion's std 0.8 left one
  # Pendulum seed in three stuck near -200 (docs/experiments.md).
  noise_type: gaussian
  noise_scale: 0.25
  exploration_steps: 2000
  # Leave a core to the learner on 2 cores.
  max_steps_per_s: 200
learner:
  train_batch_size: 256
  learning_starts: 1000
  # Observations reach the nets as the env gives them, as in SB3: classic-control and MuJoCo envs are
  # already well scaled. A running mean/std shifts the nets' inputs under them once a good policy's
  # states narrow (a balanced pole sits near 0); on InvertedPendulum that dropped DDPG and SAC from 1,000
  # in one seed in five, and turning it off kept them there (docs/experiments.md). Force/torque tasks keep
  # it on (configs/point-insertion.yaml, peg-in-hole, lap-joint). The clip is then only a guard.
  obs_norm: false
  obs_clip: 1000000.0
  min_iter_time_s: 10
stop:
  success_rate: 0.9
  time_s: 600
