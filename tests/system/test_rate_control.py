"""Rate control in a whole run: with replay.samples_per_insert the learner is held to the ratio (it trains
on ~10x more samples per inserted transition here when free, even on a loaded machine), neither side
deadlocks, and progress.csv shows the ratio."""

from __future__ import annotations

import csv
import subprocess

import pytest

from tests.support.paths import REPO
from tests.support.processes import script
from tests.support.waiting import free_port

pytestmark = pytest.mark.system


def test_samples_per_insert_is_held_and_nothing_deadlocks(tmp_path) -> None:
    out = subprocess.run(
        [script("der"), "run", str(REPO / "configs" / "point-insertion.yaml"), "--out", str(tmp_path),
         "--set", "run_id=rate", "--set", f"bus.hub=tcp/127.0.0.1:{free_port()}",
         "--set", "stop.success_rate=null", "--set", "stop.time_s=30", "--set", "learner.min_iter_time_s=5",
         "--set", "learner.learning_starts=1000", "--set", "replay.samples_per_insert=0.5"],
        cwd=REPO, capture_output=True, text=True, timeout=240, stdin=subprocess.DEVNULL,
    )  # fmt: skip
    assert out.returncode == 0, out.stdout[-3000:] + out.stderr[-3000:]
    rows = list(csv.DictReader((tmp_path / "rate" / "progress.csv").read_text().splitlines()))
    last = rows[-1]
    assert int(last["samples_refused"]) > 0, last  # the learner was held back
    # The ratio the shards hold, counted from their min_size (500 each) on: 0.5, give or take the
    # tolerance of 2 x (256 + 0.5 x 50) = 562 samples per shard over the transitions inserted since (at
    # least 90% of the env steps: the rest may wait in a worker's unfinished fragment or n-step window).
    # The learner is the faster side here, so the shards hold it near the top of that band.
    counted = 0.9 * int(last["env_steps"]) - 2 * 500
    assert counted > 2000, last
    band = 2 * 562 / counted
    assert 0.5 - band <= float(last["samples_per_insert"]) <= 0.5 + band, last
    # Nobody deadlocked: both sides kept going to the end.
    assert int(rows[-1]["env_steps"]) > int(rows[-3]["env_steps"]) > 0
    assert int(rows[-1]["learner_updates"]) > int(rows[-3]["learner_updates"]) > 0
