"""`der run`, the embedded default: Ctrl-C stops every service cleanly and leaves a checkpoint (issue 2);
the task configs train from their shipped demos. A run that stops on its iteration count, with its
summary, checkpoint and provenance, is checked where it is resumed (tests/system/test_resume.py)."""

from __future__ import annotations

import csv
import json
import signal
import subprocess

import pytest
import yaml

from tests.support.paths import REPO
from tests.support.processes import MECHANICS, script, start
from tests.support.waiting import free_port, wait_for

pytestmark = pytest.mark.system


def _args(tmp_path, *extra: str, port: int | None = None) -> list[str]:
    return [
        script("der"), "run", str(REPO / "configs" / "point-insertion.yaml"),
        "--out", str(tmp_path), "--set", f"bus.hub=tcp/127.0.0.1:{port or free_port()}",
        "--set", "learner.min_iter_time_s=3", "--set", "learner.learning_starts=500", "--set", MECHANICS,
        *extra,
    ]  # fmt: skip


def _run_dir(tmp_path):
    dirs = [d for d in tmp_path.iterdir() if d.is_dir()]
    return dirs[0] if len(dirs) == 1 else None


def test_der_run_ctrl_c_stops_cleanly_with_checkpoint(tmp_path):
    port = free_port()
    p = start(
        _args(tmp_path, "--set", "stop.time_s=300", port=port), tmp_path.parent / f"{tmp_path.name}-der.log"
    )
    try:
        wait_for(lambda: _run_dir(tmp_path) is not None and (_run_dir(tmp_path) / "progress.csv").exists()
                 and len((_run_dir(tmp_path) / "progress.csv").read_text().splitlines()) >= 2, 120,
                 "a first iteration")  # fmt: skip
        status = subprocess.run(
            [script("der"), "status", "--hub", f"tcp/127.0.0.1:{port}"],
            capture_output=True, text=True, timeout=60, stdin=subprocess.DEVNULL,
        )  # fmt: skip
        p.send_signal(signal.SIGINT)
        code = p.wait(timeout=30)
    finally:
        if p.poll() is None:
            p.kill()
    log = (tmp_path.parent / f"{tmp_path.name}-der.log").read_text()
    assert status.returncode == 0, status.stdout + status.stderr
    for role in ("replay", "pool", "learner", "actor", "worker"):
        assert f"  {role} " in status.stdout, status.stdout
    assert "size " in status.stdout and "iteration " in status.stdout
    assert code == 130, log[-3000:]
    assert "interrupted" in log
    run_dir = _run_dir(tmp_path)
    assert (run_dir / "checkpoints" / "final.pt").is_file()
    assert json.loads((run_dir / "summary.json").read_text())["reason"] == "stopped"
    for name in ("pool", "replay-0", "replay-1", "learner", "actor-0"):
        assert "stopped" in (run_dir / "logs" / f"{name}.log").read_text(), name


def test_config_show_prints_every_default_and_names_bad_keys():
    out = subprocess.run(
        [script("der"), "config", "show", str(REPO / "configs" / "point-insertion.yaml"),
         "--set", "actor.workers=3"],
        capture_output=True, text=True, timeout=60,
    )  # fmt: skip
    assert out.returncode == 0, out.stderr
    shown = yaml.safe_load(out.stdout)
    assert shown["actor"]["workers"] == 3
    assert shown["learner"]["actor_loss_coeff"] == 0.1  # a default the file does not set
    assert shown["env"]["kwargs"]["success_reward"] == 10.0
    bad = subprocess.run(
        [script("der"), "config", "show", "--set", "replay.alpah=0.5", "--set", "actor.workers=0"],
        capture_output=True, text=True, timeout=60,
    )  # fmt: skip
    assert bad.returncode == 2
    assert "replay.alpah" in bad.stderr and "actor.workers" in bad.stderr


@pytest.mark.parametrize("config", ["peg-in-hole-fast", "lap-joint-fast"])
def test_der_run_trains_a_pybullet_task_from_the_shipped_demos(tmp_path, config):
    """The 2-core task configs run end to end: file demos in every shard, iterations, a checkpoint."""
    args = [
        script("der"), "run", str(REPO / "configs" / f"{config}.yaml"), "--out", str(tmp_path),
        "--set", f"bus.hub=tcp/127.0.0.1:{free_port()}", "--set", "learner.min_iter_time_s=5",
        "--set", "learner.learning_starts=500", "--set", "stop.iterations=2", "--set", MECHANICS,
    ]  # fmt: skip
    out = subprocess.run(
        args, cwd=REPO, capture_output=True, text=True, timeout=240, stdin=subprocess.DEVNULL
    )
    assert out.returncode == 0, out.stdout[-3000:] + out.stderr[-3000:]
    run_dir = _run_dir(tmp_path)
    rows = list(csv.DictReader((run_dir / "progress.csv").read_text().splitlines()))
    assert [int(r["iteration"]) for r in rows] == [1, 2]
    last = rows[-1]
    assert int(last["env_steps"]) > 0 and int(last["learner_updates"]) > 0
    # The six shipped demos of the task's fast preset were loaded into both shards' demo zones.
    for k in (0, 1):
        assert int(last[f"shard{k}_zone_human"]) > 0, last
    assert (run_dir / "checkpoints" / "final.pt").is_file()
