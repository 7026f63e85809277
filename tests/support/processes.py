"""Helpers of the whole-run tests: service processes from their CLIs, stopped within a deadline."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import time
from pathlib import Path

from tests.support.paths import REPO

# Whole runs that check mechanics (stop rules, restarts, resume, the CLIs), not learning: their learner
# trains at most 32 samples per env step (learner.max_replay_ratio) instead of flat out (77-132 on 2 cores,
# docs/experiments.md), so it leaves the cores to the processes under test and to the unit group that
# `make test` runs beside them. The runs that must learn keep the default.
MECHANICS = "learner.max_replay_ratio=32"


def start(args: list[str], log: Path) -> subprocess.Popen:
    """Start a command with its output in `log`, from the repo root, no stdin."""
    f = open(log, "wb")  # noqa: SIM115 - the child owns it
    env = {**os.environ, "PYTHONUNBUFFERED": "1"}
    p = subprocess.Popen(
        args, cwd=REPO, stdout=f, stderr=subprocess.STDOUT, stdin=subprocess.DEVNULL, env=env
    )
    f.close()
    return p


def script(name: str) -> str:
    """A console script of this environment (der, der-replay, ...)."""
    path = Path(sys.executable).parent / name
    assert path.exists(), f"console script {name} is not installed next to {sys.executable}"
    return str(path)


def terminate(p: subprocess.Popen, within_s: float = 5.0) -> tuple[int, float]:
    """SIGTERM and wait; returns (exit code, seconds taken). Kills it if it overruns (and says so)."""
    if p.poll() is not None:
        return p.returncode, 0.0
    t0 = time.monotonic()
    p.send_signal(signal.SIGTERM)
    try:
        code = p.wait(timeout=within_s + 5)
    except subprocess.TimeoutExpired:
        p.kill()
        p.wait()
        return -9, time.monotonic() - t0
    return code, time.monotonic() - t0


def _children(pid: int) -> list[int]:
    children: set[int] = set()
    try:
        for task in Path(f"/proc/{pid}/task").iterdir():
            try:
                children.update(int(x) for x in (task / "children").read_text().split())
            except OSError:
                continue
    except OSError:
        return []
    return sorted(children)


def worker_pids(actor_pid: int) -> list[int]:
    """An actor service's worker processes, by pid: its spawned children, or the children of its
    forkserver (actor.start_method=forkserver), never multiprocessing's resource tracker (Linux /proc)."""
    out = []
    for child in _children(actor_pid):
        try:
            cmdline = Path(f"/proc/{child}/cmdline").read_bytes()
        except OSError:
            continue
        if b"forkserver import main" in cmdline:
            out += _children(child)
        elif b"spawn_main" in cmdline and b"resource_tracker" not in cmdline:
            out.append(child)
    return sorted(out)
