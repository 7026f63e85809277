"""An actor service killed with SIGKILL cannot stop its workers; they notice and exit on their own."""

from __future__ import annotations

import os
import signal
import subprocess

import pytest

from tests.support.paths import REPO
from tests.support.processes import script, start
from tests.support.waiting import free_port, wait_for

pytestmark = pytest.mark.system


def _children(pid: int) -> list[int]:
    out = subprocess.run(["ps", "-o", "pid=", "--ppid", str(pid)], capture_output=True, text=True)
    return [int(x) for x in out.stdout.split()]


def _alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    stat = subprocess.run(["ps", "-o", "stat=", "-p", str(pid)], capture_output=True, text=True).stdout
    return bool(stat.strip()) and not stat.startswith("Z")


def test_workers_exit_when_their_actor_is_killed(tmp_path):
    actor = start(
        [script("der-actor"), str(REPO / "configs" / "point-insertion.yaml"), "--run-id", "orphans",
         "--workers", "2", "--set", f"bus.hub=tcp/127.0.0.1:{free_port()}", "--set", f"out_dir={tmp_path}"],
        tmp_path / "actor.log",
    )  # fmt: skip
    try:
        log = tmp_path / "actor.log"
        wait_for(
            lambda: len(_children(actor.pid)) >= 2 and "worker 1 started" in log.read_text(), 60, "workers"
        )
        workers = _children(actor.pid)
        actor.send_signal(signal.SIGKILL)
        actor.wait(timeout=10)
        wait_for(lambda: not any(_alive(w) for w in workers), 20, "the orphaned workers to exit")
    finally:
        if actor.poll() is None:
            actor.kill()
    assert "is gone; worker" in (tmp_path / "actor.log").read_text()
