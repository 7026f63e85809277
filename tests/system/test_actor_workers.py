"""An actor service's worker processes: killed with SIGKILL, the actor cannot stop its workers, so they
notice and exit on their own; a SIGTERM to one worker stops that worker alone (cleanly) and the actor
starts it again, its sibling untouched; a worker that does not stop after its SIGTERM is killed after a
grace period, so the actor itself always ends."""

from __future__ import annotations

import contextlib
import os
import signal
import subprocess
from pathlib import Path

import pytest

from tests.support.paths import REPO
from tests.support.processes import script, start, worker_pids
from tests.support.waiting import free_port, wait_for

pytestmark = pytest.mark.system


def _start_actor(tmp_path):
    return start(
        [script("der-actor"), str(REPO / "configs" / "point-insertion.yaml"), "--run-id", "workers",
         "--workers", "2", "--set", f"bus.hub=tcp/127.0.0.1:{free_port()}", "--set", f"out_dir={tmp_path}"],
        tmp_path / "actor.log",
    )  # fmt: skip


def _both_workers(actor: subprocess.Popen, log: Path) -> list[int]:
    """The actor's two worker pids, once both have started."""
    started = lambda: len(worker_pids(actor.pid)) == 2 and "worker 1 started" in log.read_text()  # noqa: E731
    wait_for(started, 60, "both workers to start")
    return worker_pids(actor.pid)


def _alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    stat = subprocess.run(["ps", "-o", "stat=", "-p", str(pid)], capture_output=True, text=True).stdout
    return bool(stat.strip()) and not stat.startswith("Z")


def test_workers_exit_when_their_actor_is_killed(tmp_path):
    actor = _start_actor(tmp_path)
    try:
        workers = _both_workers(actor, tmp_path / "actor.log")
        actor.send_signal(signal.SIGKILL)
        actor.wait(timeout=10)
        wait_for(lambda: not any(_alive(w) for w in workers), 20, "the orphaned workers to exit")
    finally:
        if actor.poll() is None:
            actor.kill()
    assert "is gone; worker" in (tmp_path / "actor.log").read_text()


def test_a_sigterm_to_one_worker_stops_it_alone_and_the_actor_restarts_it(tmp_path):
    actor = _start_actor(tmp_path)
    log = tmp_path / "actor.log"
    try:
        target, sibling = _both_workers(actor, log)
        os.kill(target, signal.SIGTERM)
        wait_for(lambda: not _alive(target), 20, "the signalled worker to stop")
        wait_for(lambda: len(worker_pids(actor.pid)) == 2, 30, "the actor to start it again")
        assert _alive(sibling) and sibling in worker_pids(actor.pid)  # the sibling never stopped
        text = log.read_text()
        assert "died (exit code 0); restarting" in text  # it stopped cleanly, then came back
        assert text.count(" stopped (incarnation") == 1  # one worker's clean stop, not both
        code = actor.wait(timeout=1) if actor.poll() is not None else None
        assert code is None, f"the actor exited ({code})"
    finally:
        if actor.poll() is None:
            actor.send_signal(signal.SIGTERM)
            actor.wait(timeout=30)
    assert actor.returncode == 0


def test_a_worker_that_ignores_its_sigterm_is_killed_after_the_grace_period(tmp_path):
    actor = _start_actor(tmp_path)
    log = tmp_path / "actor.log"
    try:
        stuck, other = _both_workers(actor, log)
        os.kill(stuck, signal.SIGSTOP)  # a stopped process takes no signal but SIGKILL
        actor.send_signal(signal.SIGTERM)
        code = actor.wait(timeout=40)
    finally:
        if actor.poll() is None:
            actor.kill()
        for pid in (stuck, other):
            with contextlib.suppress(ProcessLookupError):
                os.kill(pid, signal.SIGCONT)
    text = log.read_text()
    assert code == 0, text[-3000:]
    assert "did not stop in time; terminating" in text and "after SIGTERM; killing it" in text, text[-3000:]
    assert not _alive(stuck) and not _alive(other)
