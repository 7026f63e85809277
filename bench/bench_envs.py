"""PyBullet task speed: env.step against a bare PyBullet loop of the same scene, in the same run.

For each task and preset, "ours" is decisions per second of ``env.step`` under a seeded random policy
(resets included, so episodes with contact and without). The baseline steps the very same scene (built
by the env, then left alone) with bare ``p.stepSimulation`` calls, ``sim_steps_per_action`` per
decision and nothing else: no control, no IK, no observation, no contact query. The ratio is the share
of the raw simulator speed the env keeps; 1 - ratio is our overhead.
"""

from __future__ import annotations

import numpy as np
import pybullet as p
from timing import median_rate

from shared.envs import make_env

DECISIONS = {"fast": 60, "paper": 600}


def bench(task: str, preset: str) -> tuple[float, float]:
    env = make_env(task, preset=preset)
    base = env.unwrapped
    rng = np.random.default_rng(0)
    env.reset(seed=0)

    def step() -> None:
        _, _, term, trunc, _ = env.step(rng.uniform(-1, 1, 6).astype(np.float32))
        if term or trunc:
            env.reset(seed=int(rng.integers(1 << 30)))

    n = DECISIONS[preset]
    ours = median_rate(lambda: [step() for _ in range(n)], 1) * n
    env.reset(seed=0)
    cid, k = base._cid, base.sim_steps_per_action

    def bare() -> None:
        for _ in range(k):
            p.stepSimulation(physicsClientId=cid)

    bare_rate = median_rate(lambda: [bare() for _ in range(n)], 1) * n
    env.close()
    return ours, bare_rate


def main() -> None:
    for task in ("peg-in-hole", "lap-joint"):
        for preset in ("fast", "paper"):
            ours, bare = bench(task, preset)
            name = f"env_{task.replace('-', '_')}_{preset}"
            print(
                f"bench {name}: ours={ours:.1f} baseline={bare:.1f} ratio={ours / bare:.3f} unit=decisions/s"
            )


if __name__ == "__main__":
    main()
