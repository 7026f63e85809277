"""`der experiment` end to end (issue 10): a grid of real `der run`s finishes and is indexed; a second
invocation reruns nothing; a run the grid gains, interrupted by Ctrl-C, is refused without --resume and
continued with it, its progress.csv going on from where it stopped."""

from __future__ import annotations

import csv
import json
import signal
import subprocess
from pathlib import Path

import pytest

from tests.support.paths import REPO
from tests.support.processes import MECHANICS, script, start
from tests.support.waiting import wait_for

pytestmark = pytest.mark.system

QUICK = ["learner.min_iter_time_s=2", "learner.learning_starts=300", "stop.success_rate=null",
         "stop.time_s=120", "actor.workers=1", MECHANICS]  # fmt: skip


def _grid(tmp_path: Path, seeds: list[int], iterations: int) -> Path:
    p = tmp_path / "grid.yaml"
    base = str(REPO / "configs" / "point-insertion.yaml")
    grid = {"base": base, "out": str(tmp_path / "out"), "set": [*QUICK, f"stop.iterations={iterations}"],
            "grid": {"seed": seeds}}  # fmt: skip
    p.write_text(json.dumps(grid))  # JSON is YAML
    return p


def _der(*args: str, timeout: float = 240) -> subprocess.CompletedProcess:
    return subprocess.run([script("der"), "experiment", *args], cwd=REPO, capture_output=True, text=True,
                          timeout=timeout, stdin=subprocess.DEVNULL)  # fmt: skip


def _rows(run_dir: Path) -> list[dict[str, str]]:
    path = run_dir / "progress.csv"
    return list(csv.DictReader(path.read_text().splitlines())) if path.is_file() else []


def test_a_grid_runs_indexes_skips_what_is_done_and_resumes_what_was_interrupted(tmp_path: Path) -> None:
    out = tmp_path / "out"
    first = _der(str(_grid(tmp_path, [0], 2)))
    assert first.returncode == 0, first.stdout + first.stderr
    index = json.loads((out / "index.json").read_text())
    assert [(r["status"], r["params"], r["reason"]) for r in index["runs"]] == [
        ("done", {"seed": 0}, "reached 2 iterations")
    ]
    assert len(_rows(out / index["runs"][0]["run_dir"])) == 2
    summaries = {r["name"]: (out / r["name"] / "summary.json").stat().st_mtime_ns for r in index["runs"]}

    again = _der(str(_grid(tmp_path, [0], 2)))
    assert again.returncode == 0 and "1 done, 0 to run" in again.stdout, again.stdout + again.stderr
    assert summaries == {n: (out / n / "summary.json").stat().st_mtime_ns for n in summaries}

    # A second seed with a longer budget: Ctrl-C once it has checkpointed an iteration.
    grid = _grid(tmp_path, [0, 1], 4)
    run_dir = out / "seed-1"
    proc = start([script("der"), "experiment", str(grid)], tmp_path / "experiment.log")
    try:
        wait_for(lambda: len(_rows(run_dir)) >= 1 and (run_dir / "checkpoints" / "latest.pt").is_file(), 240,
                 "seed 1's first iteration")  # fmt: skip
        proc.send_signal(signal.SIGINT)
        assert proc.wait(timeout=90) == 130
    finally:
        if proc.poll() is None:  # a failed wait: Ctrl-C all the same, so the der run it started stops too
            proc.send_signal(signal.SIGINT)
            try:
                proc.wait(timeout=90)
            except subprocess.TimeoutExpired:
                proc.kill()
    stopped_at = len(_rows(run_dir))
    assert 1 <= stopped_at < 4
    index = json.loads((out / "index.json").read_text())
    assert [(r["status"], r["params"]) for r in index["runs"]] == [
        ("done", {"seed": 0}),
        ("interrupted", {"seed": 1}),
    ]

    refused = _der(str(grid))
    assert refused.returncode == 2 and "seed-1" in refused.stderr and "--resume" in refused.stderr
    resumed = _der(str(grid), "--resume")
    assert resumed.returncode == 0, resumed.stdout + resumed.stderr
    assert "resuming seed-1" in resumed.stdout
    rows = _rows(run_dir)
    assert [int(r["iteration"]) for r in rows] == [1, 2, 3, 4]  # went on from where it stopped
    assert json.loads((out / "index.json").read_text())["runs"][1]["status"] == "done"
