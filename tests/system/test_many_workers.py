"""Many workers learn (issues 33 and 35): `der run` of the embedded default with the paper's 30 workers,
paced to the same 300 env steps/s in all as its 2 workers and holding the same trained samples per env
step (learner.replay_ratio=128), reaches 0.8 success within twice the env steps 2 workers need, and its
critic's mean Q never leaves the range the rewards allow.

"What 2 workers need" is measured by the protocol docs/results/many-workers/PROTOCOL.md (10 seeds an arm,
interleaved; its figures in claim.json beside it, which this test reads): the slowest of the 2-worker
seeds, so a run here fails only when 30 workers need more than twice what every 2-worker seed needed.
The protocol's own test of the claim is statistical (scripts/workers_claim.py); one run cannot be.

Before issue 33's fix the random warm-up and the weights' lag were counted per worker: 30 workers took
30,000 uniform random steps and acted on weights up to 12,000 env steps old; no such run found a success
by 36,000-43,000 env steps, and their mean Q went to 26-10,125 (docs/experiments.md)."""

from __future__ import annotations

import csv
import json
import math
import subprocess

import pytest

from tests.support.paths import REPO
from tests.support.processes import script
from tests.support.waiting import free_port

pytestmark = [pytest.mark.system, pytest.mark.slow]

WORKERS, RATE = 30, 10  # x 10 steps/s = the default's 2 x 150
CLAIM = REPO / "docs" / "results" / "many-workers" / "claim.json"


def test_thirty_workers_reach_0_8_within_twice_what_two_need_and_their_critic_stays_in_range(tmp_path):
    claim = json.loads(CLAIM.read_text())
    two_need = claim["max_steps"]["few"]
    assert math.isfinite(two_need) and claim["reached"]["few"] == claim["seeds"]["few"], claim
    budget = int(2 * two_need)
    out = subprocess.run(
        [
            script("der"), "run", str(REPO / "configs" / "point-insertion.yaml"), "--out", str(tmp_path),
            "--set", f"bus.hub=tcp/127.0.0.1:{free_port()}", "--set", f"actor.workers={WORKERS}",
            "--set", f"actor.max_steps_per_s={RATE}", "--set", "learner.replay_ratio=128",
            "--set", "stop.success_rate=0.8", "--set", "stop.success_window=1",
            "--set", f"stop.env_steps={budget}", "--set", "stop.time_s=600",
        ],
        cwd=REPO, capture_output=True, text=True, timeout=780, stdin=subprocess.DEVNULL,
    )  # fmt: skip
    assert out.returncode == 0, out.stdout[-3000:] + out.stderr[-3000:]
    (run_dir,) = [d for d in tmp_path.iterdir() if d.is_dir()]
    summary = json.loads((run_dir / "summary.json").read_text())
    rows = list(csv.DictReader((run_dir / "progress.csv").read_text().splitlines()))
    table = "\n".join(f"{r['env_steps']:>7} {r['success_rate']:>6} {r['mean_q']:>8} {r['q_bound']:>8}"
                      for r in rows)  # fmt: skip
    assert summary["reason"].startswith("success_rate"), f"{summary['reason']} (budget {budget:,})\n{table}"
    assert summary["env_steps"] <= budget, table
    assert summary["q_range"]["excursions"] == 0, table
    assert "outside the range the rewards allow" not in out.stderr, out.stderr[-2000:]
    bound = summary["q_range"]["bound"]
    assert 5.0 < bound < 50.0, bound  # point-insertion's rewards: returns between about -15 and +10
