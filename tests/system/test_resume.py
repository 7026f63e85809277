"""Issue 7, resume: a learner killed mid-run is resumed by `der run` (versions continue, progress.csv
keeps every earlier row once), and `der run --resume RUN_DIR` continues a run that stopped on its
iteration count (issue 2: a short run ends with a summary, a checkpoint and its code's provenance)."""

from __future__ import annotations

import csv
import json
import os
import signal
import subprocess
import time
from pathlib import Path

import pytest

from der.run.provenance import code_provenance, read_code
from tests.support.paths import REPO
from tests.support.processes import MECHANICS, script, start, terminate
from tests.support.waiting import free_port, wait_for

pytestmark = pytest.mark.system

CONFIG = str(REPO / "configs" / "point-insertion.yaml")
QUICK = ["--set", "learner.min_iter_time_s=3", "--set", "learner.learning_starts=500",
         "--set", "stop.success_rate=null", "--set", MECHANICS]  # fmt: skip
# The killed-learner run's training time over both lives: the learner is killed after its third 3 s
# iteration (9-12 s in), and the time it is down does not count, so the resumed learner closes at least
# four more iterations.
BUDGET_S = 25


def _rows(run_dir: Path) -> list[dict[str, str]]:
    path = run_dir / "progress.csv"
    return list(csv.DictReader(path.read_text().splitlines())) if path.is_file() else []


def _pid_of(needle: str, run_id: str) -> int:
    for p in os.listdir("/proc"):
        if p.isdigit():
            try:
                cmd = Path(f"/proc/{p}/cmdline").read_bytes().replace(b"\0", b" ").decode()
            except OSError:
                continue
            if needle in cmd and run_id in cmd:
                return int(p)
    raise AssertionError(f"no process running {needle} for run {run_id}")


def _check_rows(rows: list[dict[str, str]]) -> None:
    assert [int(r["iteration"]) for r in rows] == list(range(1, len(rows) + 1)), (
        "each iteration once, in order"
    )
    for key in ("weights_version", "env_steps", "learner_updates"):
        values = [int(r[key]) for r in rows]
        assert values == sorted(values), f"{key} went backwards: {values}"


def test_a_killed_learner_is_resumed_and_the_run_goes_on(tmp_path: Path) -> None:
    run = start([script("der"), "run", CONFIG, "--out", str(tmp_path), "--set", "run_id=lkill",
                 "--set", f"bus.hub=tcp/127.0.0.1:{free_port()}", "--set", f"stop.time_s={BUDGET_S}", *QUICK],
                tmp_path / "der.log")  # fmt: skip
    run_dir = tmp_path / "lkill"
    try:
        wait_for(lambda: len(_rows(run_dir)) >= 3 and int(_rows(run_dir)[-1]["learner_updates"]) > 0, 120,
                 "three iterations with training")  # fmt: skip
        os.kill(_pid_of("services.learner", "lkill"), signal.SIGKILL)
        killed_at = len(_rows(run_dir))
        before = _rows(run_dir)
        assert run.wait(timeout=180) == 0, (tmp_path / "der.log").read_text()[-3000:]
    finally:
        terminate(run)
    out = (tmp_path / "der.log").read_text()
    assert "learner crashed (exit code -9: killed by SIGKILL); restarting (1/3) from its checkpoint" in out, (
        out
    )
    assert f"time budget {BUDGET_S} s spent" in out
    learner_log = (run_dir / "logs" / "learner.log").read_text()
    assert "resumed from latest.pt" in learner_log
    rows = _rows(run_dir)
    _check_rows(rows)
    assert len(rows) > killed_at
    # The rows up to the checkpoint are the very rows written before the kill; the rest came after.
    kept = max(k for k in range(len(before) + 1) if rows[:k] == before[:k])
    assert kept >= killed_at - 1  # at most the one row closed after the last checkpoint is redone
    resumed_at = kept
    old_versions = [int(r["weights_version"]) for r in before]
    new_versions = [int(r["weights_version"]) for r in rows[resumed_at:]]
    assert min(new_versions) > max(old_versions), "a resumed learner reused weights versions"


def test_a_run_stops_on_its_iteration_count_and_der_run_resume_continues_it(tmp_path: Path) -> None:
    port = free_port()
    first = subprocess.run(
        [script("der"), "run", CONFIG, "--out", str(tmp_path), "--set", "run_id=again",
         "--set", f"bus.hub=tcp/127.0.0.1:{port}", "--set", "stop.iterations=2", *QUICK],
        cwd=REPO, capture_output=True, text=True, timeout=180, stdin=subprocess.DEVNULL,
    )  # fmt: skip
    assert first.returncode == 0, first.stdout[-2000:] + first.stderr[-2000:]
    run_dir = tmp_path / "again"
    assert "reached 2 iterations" in first.stdout and str(run_dir) in first.stdout
    rows = _rows(run_dir)
    assert [r["iteration"] for r in rows] == ["1", "2"] and int(rows[-1]["env_steps"]) > 0
    assert json.loads((run_dir / "summary.json").read_text())["iterations"] == 2
    assert (run_dir / "checkpoints" / "final.pt").is_file() and (run_dir / "config.yaml").is_file()
    code = read_code(run_dir)  # the code that made the run: one entry, this start's
    assert len(code) == 1 and code[0]["resumed"] is False and code[0]["der"]
    assert code[0]["commit"] == code_provenance()["commit"] and code[0]["libraries"]["torch"]
    time.sleep(1)
    second = subprocess.run(
        [script("der"), "run", "--resume", str(run_dir), "--set", "stop.iterations=4"],
        cwd=REPO, capture_output=True, text=True, timeout=180, stdin=subprocess.DEVNULL,
    )  # fmt: skip
    assert second.returncode == 0, second.stdout[-2000:] + second.stderr[-2000:]
    assert "resuming run again" in second.stdout and "reached 4 iterations" in second.stdout
    rows = _rows(run_dir)
    _check_rows(rows)
    assert len(rows) == 4
    assert "resumed from final.pt" in (run_dir / "logs" / "learner.log").read_text()
    assert [c["resumed"] for c in read_code(run_dir)] == [False, True]
    for shard in ("replay-0", "replay-1"):
        assert "restored:" in (run_dir / "logs" / f"{shard}.log").read_text()
    # episodes.csv kept the first life's episodes (up to its checkpoint) and goes on from there.
    steps = [int(r["env_steps"]) for r in csv.DictReader((run_dir / "episodes.csv").read_text().splitlines())]
    assert steps and steps == sorted(steps) and steps[-1] >= int(rows[1]["env_steps"])
    # Resuming with another algorithm is refused by name, and no summary of an earlier life is shown.
    third = subprocess.run(
        [script("der"), "run", "--resume", str(run_dir), "--set", "learner.algorithm=sac"],
        cwd=REPO, capture_output=True, text=True, timeout=180, stdin=subprocess.DEVNULL,
    )  # fmt: skip
    assert third.returncode == 1, third.stdout[-2000:] + third.stderr[-2000:]
    assert "algorithm is 'ddpg', expected 'sac'" in third.stderr
    assert "finished:" not in third.stdout


def test_resume_refuses_what_is_not_a_run_directory(tmp_path: Path) -> None:
    out = subprocess.run([script("der"), "run", "--resume", str(tmp_path)], cwd=REPO, capture_output=True,
                         text=True, timeout=60, stdin=subprocess.DEVNULL)  # fmt: skip
    assert out.returncode == 2 and "has no config.yaml" in out.stderr
    # A run directory whose learner never wrote a checkpoint is refused too, unless --fresh (issue 36,
    # class 7: on main it started its learner afresh over the run's progress.csv and episodes.csv).
    (tmp_path / "config.yaml").write_text("seed: 1\n")
    out = subprocess.run([script("der"), "run", "--resume", str(tmp_path)], cwd=REPO, capture_output=True,
                         text=True, timeout=60, stdin=subprocess.DEVNULL)  # fmt: skip
    assert out.returncode == 2 and "no learner checkpoint" in out.stderr, out.stderr
    assert "--fresh" in out.stderr
    out = subprocess.run([script("der"), "run", "configs/point-insertion.yaml", "--fresh"], cwd=REPO,
                         capture_output=True, text=True, timeout=60, stdin=subprocess.DEVNULL)  # fmt: skip
    assert out.returncode == 2 and "--fresh goes with --resume" in out.stderr, out.stderr
    out = subprocess.run([script("der"), "run"], cwd=REPO, capture_output=True, text=True, timeout=60,
                         stdin=subprocess.DEVNULL)  # fmt: skip
    assert out.returncode == 2 and "needs a CONFIG" in out.stderr
