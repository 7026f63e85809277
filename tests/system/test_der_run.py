"""`der run`, the embedded default: Ctrl-C stops every service cleanly and leaves a checkpoint (issue 2);
the task configs train from their shipped demos. A run that stops on its iteration count, with its
summary, checkpoint and provenance, is checked where it is resumed (tests/system/test_resume.py)."""

from __future__ import annotations

import contextlib
import csv
import json
import os
import signal
import subprocess
from datetime import datetime
from pathlib import Path

import pytest
import yaml

from tests.support.paths import REPO
from tests.support.processes import MECHANICS, script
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


def _start_in_terminal(args: list[str], log: Path) -> subprocess.Popen:
    """`der run` as a shell in a terminal starts it: the leader of its own process group, so that a Ctrl-C
    (SIGINT to the whole foreground group, os.killpg here) reaches it and whatever shares its group."""
    with open(log, "wb") as f:
        return subprocess.Popen(args, cwd=REPO, stdout=f, stderr=subprocess.STDOUT, stdin=subprocess.DEVNULL,
                                start_new_session=True)  # fmt: skip


def _stamp(log: Path, text: str) -> datetime:
    line = next(ln for ln in log.read_text().splitlines() if text in ln)
    return datetime.strptime(line[:23], "%Y-%m-%d %H:%M:%S,%f")


def test_der_run_ctrl_c_stops_cleanly_with_checkpoint(tmp_path):
    port = free_port()
    p = _start_in_terminal(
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
        os.killpg(p.pid, signal.SIGINT)  # Ctrl-C in the terminal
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
    logs = {
        name: run_dir / "logs" / f"{name}.log"
        for name in ("pool", "replay-0", "replay-1", "learner", "actor-0")
    }
    for name, path in logs.items():
        text = path.read_text()
        assert "stopped" in text, name
        # The Ctrl-C reached der run alone (each service has a session of its own); der run stopped them.
        assert "received SIGTERM" in text and "received SIGINT" not in text, (name, text[-2000:])
    # In order: the learner (checkpoint, summary), then the actor (its last fragments acknowledged), then
    # the shards and the pool.
    learner_done = _stamp(logs["learner"], "INFO der.learner.0: stopped")
    actor_told, actor_done = (
        _stamp(logs["actor-0"], "received SIGTERM"),
        _stamp(logs["actor-0"], "der.actor.0: stopped"),
    )
    assert learner_done <= actor_told
    for name in ("pool", "replay-0", "replay-1"):
        assert actor_done <= _stamp(logs[name], "received SIGTERM"), name


def _service_pids(supervisor: int) -> list[int]:
    """The processes `der run` (pid `supervisor`) started: their environment names it."""
    pids = []
    for d in Path("/proc").iterdir():
        if d.name.isdigit():
            try:
                if f"DER_SUPERVISOR_PID={supervisor}".encode() in (d / "environ").read_bytes().split(b"\0"):
                    pids.append(int(d.name))
            except OSError:
                continue
    return pids


def test_services_stop_by_themselves_when_der_run_is_killed(tmp_path):
    p = _start_in_terminal(
        _args(tmp_path, "--set", "stop.time_s=300"), tmp_path.parent / f"{tmp_path.name}-der.log"
    )
    try:
        run_dir = lambda: _run_dir(tmp_path)  # noqa: E731
        wait_for(
            lambda: run_dir() is not None and (run_dir() / "progress.csv").exists(), 120, "the run to start"
        )
        services = wait_for(lambda: s if len(s := _service_pids(p.pid)) >= 5 else None, 60, "the services")
        p.kill()  # SIGKILL: der run cannot stop anything itself
        p.wait(timeout=10)

        def gone() -> bool:
            return not any(Path(f"/proc/{pid}").exists() and b"Z" not in _state(pid) for pid in services)

        wait_for(gone, 60, "every service to stop after der run died")
    finally:
        if p.poll() is None:
            p.kill()
        for pid in _service_pids(p.pid):
            with contextlib.suppress(ProcessLookupError):
                os.kill(pid, signal.SIGKILL)
    run_dir = _run_dir(tmp_path)
    for name in ("pool", "replay-0", "replay-1", "learner", "actor-0"):
        text = (run_dir / "logs" / f"{name}.log").read_text()
        assert f"der run (pid {p.pid}) is gone; stopping" in text and "stopped" in text, (name, text[-2000:])
    assert (run_dir / "checkpoints" / "final.pt").is_file()  # the learner finished as at a stop


def _state(pid: int) -> bytes:
    try:
        return Path(f"/proc/{pid}/stat").read_bytes().split(b") ", 1)[1][:1]
    except (OSError, IndexError):
        return b"Z"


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
