"""Demos for a gymnasium env der has no demonstrator for (issue 6): recorded with a hand-written
controller (`der demo record --policy`), trained on with `demos.source: files`, and carried through
a Minari dataset and back unchanged."""

from __future__ import annotations

import csv
import subprocess

import numpy as np
import pytest

from der.cli import main
from shared.demos.files import load
from tests.support.paths import REPO
from tests.support.processes import MECHANICS, script
from tests.support.waiting import free_port

pytestmark = pytest.mark.system

RULE = ["--success", "return_threshold", "--return-threshold", "-200"]


def test_policy_demos_of_pendulum_train_and_round_trip_through_minari(tmp_path, monkeypatch):
    monkeypatch.chdir(REPO)  # examples.controllers is importable from the repo root, as for a user
    demos_dir = tmp_path / "demos"
    assert main(["demo", "record", "--task", "Pendulum-v1", "--policy", "examples.controllers:pendulum",
                 *RULE, "--count", "3", "--out", str(demos_dir)]) == 0  # fmt: skip
    files = sorted(demos_dir.glob("*.npz"))
    assert [f.name for f in files] == [f"Pendulum-v1-policy-{i:02d}.npz" for i in range(3)]
    recorded = [load(f) for f in files]
    assert all(d.success and d.episode_return >= -200 and d.source == "policy" for d in recorded)
    assert all(d.device == "policy:examples.controllers:pendulum" and d.steps == 200 for d in recorded)
    assert all(np.abs(d.action).max() <= 2.0 for d in recorded)  # the env's own torque units
    assert main(["demo", "replay", *map(str, files)]) == 0

    # Minari: export, import, and nothing changed.
    root = tmp_path / "minari"
    assert main(["demo", "export", str(demos_dir), "--dataset-id", "der/pendulum/controller-v0",
                 "--root", str(root)]) == 0  # fmt: skip
    back_dir = tmp_path / "imported"
    assert (
        main(["demo", "import", "der/pendulum/controller-v0", "--root", str(root), "--out", str(back_dir)])
        == 0
    )
    back = [load(f) for f in sorted(back_dir.glob("*.npz"))]
    assert len(back) == 3
    for a, b in zip(recorded, back, strict=True):
        assert all(np.array_equal(getattr(a, k), getattr(b, k)) for k in ("obs", "action", "reward"))
        assert a.meta() == b.meta()

    # Train on the imported copies: every shard preloads them, the learner trains.
    out = subprocess.run(
        [script("der"), "run", str(REPO / "configs" / "gymnasium.yaml"), "--out", str(tmp_path / "runs"),
         "--set", f"bus.hub=tcp/127.0.0.1:{free_port()}", "--set", "replay.structure=all_shots_all",
         "--set", "demos.source=files", "--set", f"demos.path={back_dir}", "--set", "demos.count=3",
         "--set", "stop.iterations=2", "--set", "stop.success_rate=null",
         "--set", "learner.min_iter_time_s=3", "--set", "learner.learning_starts=500", "--set", MECHANICS],
        cwd=REPO, capture_output=True, text=True, timeout=240, stdin=subprocess.DEVNULL,
    )  # fmt: skip
    assert out.returncode == 0, out.stdout[-3000:] + out.stderr[-3000:]
    assert f"demos: 3 of Pendulum-v1 from {back_dir} (600 transitions)" in out.stdout
    (run_dir,) = (tmp_path / "runs").iterdir()
    rows = list(csv.DictReader((run_dir / "progress.csv").read_text().splitlines()))
    last = rows[-1]
    assert int(last["learner_updates"]) > 0 and int(last["env_steps"]) > 0
    assert int(last["shard0_zone_human"]) == int(last["shard1_zone_human"]) == 600, last
