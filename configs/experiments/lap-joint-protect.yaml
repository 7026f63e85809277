# A follow-up to lap-joint-fast (issue 10): does DER's rule of replacing the human demos with the pool's
# successes cost learning on lap-joint? With DER on, a refresh adds a pool episode to each demo zone and
# the oldest transitions go; the six human demos are gone a few refreshes after the first success. In
# lap-joint-fast's all_shots_all DER seed 2 the first success came at 9,051 env steps, during the
# exploration noise, and the zones held copies of that one episode for the next 110,000 env steps.
# replay.protect_human_demos=true keeps the human demos in the zone and lets pool episodes replace only
# pool episodes (each shard's zone: 1,000 slots, 626 of them the demos, so one pool episode at a time; the
# agent ring is 99,000 in every arm). Everything else is lap-joint-fast's all_shots_all, so its DER and no-DER runs are this
# grid's protect=false runs: --reuse copies those 6 and runs the 3 new ones.
#   der experiment configs/experiments/lap-joint-protect.yaml --reuse docs/results/lap-joint-fast
#   der plot runs/experiments/lap-joint-protect --rows der.enabled --lines replay.protect_human_demos
base: ../lap-joint-fast.yaml
set:
  - replay.structure=all_shots_all
  - learner.replay_ratio=128
  - stop.env_steps=300000
  - stop.success_window=3
  - stop.time_s=7200  # a guard only: the env-step budget is what binds
grid:
  - replay.protect_human_demos: [false]
    der.enabled: [true, false]
    seed: [0, 1, 2]
  - replay.protect_human_demos: [true]
    der.enabled: [true]
    seed: [0, 1, 2]
