# The paper's 30 workers against 2 on point-insertion, per env step (issue 35): does scaling the actors
# out cost sample efficiency? Protocol (written before the runs): docs/results/PROTOCOL-workers.md.
#   der experiment configs/experiments/many-workers.yaml && der plot runs/experiments/many-workers
# Both arms: 300 env steps/s in all at most (2 x 150, 30 x 10, paced so that 30 worker processes fit on
# this machine's 2 cores), the same trained samples per env step (learner.replay_ratio, held by the
# shards' rate control whichever side is faster), everything else the embedded default. Seed-major: the
# arms alternate, so a slower or busier hour hits both alike. 20 runs, about an hour here.
base: ../point-insertion.yaml
set:
  - learner.replay_ratio=128
  - stop.success_rate=0.8
  - stop.success_window=1
  - stop.env_steps=60000
  - stop.time_s=900  # a guard only: the success rule or the env-step budget ends a run
grid:
  - {actor.workers: [2], actor.max_steps_per_s: [150], seed: [0]}
  - {actor.workers: [30], actor.max_steps_per_s: [10], seed: [0]}
  - {actor.workers: [2], actor.max_steps_per_s: [150], seed: [1]}
  - {actor.workers: [30], actor.max_steps_per_s: [10], seed: [1]}
  - {actor.workers: [2], actor.max_steps_per_s: [150], seed: [2]}
  - {actor.workers: [30], actor.max_steps_per_s: [10], seed: [2]}
  - {actor.workers: [2], actor.max_steps_per_s: [150], seed: [3]}
  - {actor.workers: [30], actor.max_steps_per_s: [10], seed: [3]}
  - {actor.workers: [2], actor.max_steps_per_s: [150], seed: [4]}
  - {actor.workers: [30], actor.max_steps_per_s: [10], seed: [4]}
  - {actor.workers: [2], actor.max_steps_per_s: [150], seed: [5]}
  - {actor.workers: [30], actor.max_steps_per_s: [10], seed: [5]}
  - {actor.workers: [2], actor.max_steps_per_s: [150], seed: [6]}
  - {actor.workers: [30], actor.max_steps_per_s: [10], seed: [6]}
  - {actor.workers: [2], actor.max_steps_per_s: [150], seed: [7]}
  - {actor.workers: [30], actor.max_steps_per_s: [10], seed: [7]}
  - {actor.workers: [2], actor.max_steps_per_s: [150], seed: [8]}
  - {actor.workers: [30], actor.max_steps_per_s: [10], seed: [8]}
  - {actor.workers: [2], actor.max_steps_per_s: [150], seed: [9]}
  - {actor.workers: [30], actor.max_steps_per_s: [10], seed: [9]}
