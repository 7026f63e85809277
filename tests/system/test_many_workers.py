"""Many workers learn (issue 33): `der run` of the embedded default with the paper's 30 workers, paced to
the same 300 env steps/s in all as its 2 workers, reaches 0.5 success within 72,000 env steps (2-worker
runs need 15,000-30,000 for 0.8) and its critic's mean Q never leaves the range the rewards allow.

Before the fix the random warm-up and the weights' lag were counted per worker: 30 workers took 30,000
uniform random steps and acted on weights up to 12,000 env steps old; no such run found a success by
36,000-43,000 env steps, and their mean Q went to 26-10,125 (docs/experiments.md)."""

from __future__ import annotations

import csv
import json
import subprocess

import pytest

from tests.support.paths import REPO
from tests.support.processes import script
from tests.support.waiting import free_port

pytestmark = [pytest.mark.system, pytest.mark.slow]

WORKERS, RATE = 30, 10  # x 10 steps/s = the default's 2 x 150
# 30 workers reached 0.5 at 30,000-39,000 in four runs after the fix; of four runs on 2026-12-23, one
# had 0.47 at 48,041 (its first success at 42,216) and one reached 0.5 at 52,913: 30 processes on 2
# cores do not run alike twice. The run stops at 0.5, so only such a run takes longer. The broken runs
# never found a success by 36,000-43,000 and their critic left its range (the q_range check below).
BUDGET_ENV_STEPS = 72_000


def test_thirty_workers_learn_and_their_critic_stays_in_range(tmp_path):
    out = subprocess.run(
        [
            script("der"), "run", str(REPO / "configs" / "point-insertion.yaml"), "--out", str(tmp_path),
            "--set", f"bus.hub=tcp/127.0.0.1:{free_port()}", "--set", f"actor.workers={WORKERS}",
            "--set", f"actor.max_steps_per_s={RATE}", "--set", "stop.success_rate=0.5",
            "--set", f"stop.env_steps={BUDGET_ENV_STEPS}", "--set", "stop.time_s=480",
        ],
        cwd=REPO, capture_output=True, text=True, timeout=720, stdin=subprocess.DEVNULL,
    )  # fmt: skip
    assert out.returncode == 0, out.stdout[-3000:] + out.stderr[-3000:]
    (run_dir,) = [d for d in tmp_path.iterdir() if d.is_dir()]
    summary = json.loads((run_dir / "summary.json").read_text())
    rows = list(csv.DictReader((run_dir / "progress.csv").read_text().splitlines()))
    table = "\n".join(f"{r['env_steps']:>7} {r['success_rate']:>6} {r['mean_q']:>8} {r['q_bound']:>8}"
                      for r in rows)  # fmt: skip
    assert summary["reason"].startswith("success_rate"), f"{summary['reason']}\n{table}"
    assert summary["env_steps"] <= BUDGET_ENV_STEPS + 3_000, table  # an iteration may run over a little
    assert summary["q_range"]["excursions"] == 0, table
    assert "outside the range the rewards allow" not in out.stderr, out.stderr[-2000:]
    bound = summary["q_range"]["bound"]
    assert 5.0 < bound < 50.0, bound  # point-insertion's rewards: returns between about -15 and +10
