"""An actor service's worker processes: killed with SIGKILL, the actor cannot stop its workers, so they
notice and exit on their own; a SIGTERM to one worker stops that worker alone (cleanly) and the actor
starts it again, its sibling untouched; a worker that does not stop after its SIGTERM is killed after a
grace period, so the actor itself always ends. Workers forked by a forkserver (actor.start_method) and
processes of several workers (actor.envs_per_process) keep the same rules."""

from __future__ import annotations

import contextlib
import os
import re
import signal
import subprocess
from pathlib import Path

import pytest

from tests.support.paths import REPO
from tests.support.processes import script, start, worker_pids
from tests.support.waiting import free_port, wait_for

pytestmark = pytest.mark.system


def _start_actor(tmp_path, *sets: str):
    return start(
        [script("der-actor"), str(REPO / "configs" / "point-insertion.yaml"), "--run-id", "workers",
         "--workers", "2", "--set", f"bus.hub=tcp/127.0.0.1:{free_port()}", "--set", f"out_dir={tmp_path}",
         *(a for kv in sets for a in ("--set", kv))],
        tmp_path / "actor.log",
    )  # fmt: skip


def _both_workers(actor: subprocess.Popen, log: Path) -> list[int]:
    """The actor's two worker pids, once both have started."""

    # Both must have logged: a worker still importing has not yet set its SIGTERM handler (one signalled
    # then dies of the signal, exit -15, and the actor restarts it all the same).
    def started() -> bool:
        text = log.read_text()
        return len(worker_pids(actor.pid)) == 2 and all(f"worker {i} started" in text for i in (0, 1))

    wait_for(started, 60, "both workers to start")
    return worker_pids(actor.pid)


def _alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    stat = subprocess.run(["ps", "-o", "stat=", "-p", str(pid)], capture_output=True, text=True).stdout
    return bool(stat.strip()) and not stat.startswith("Z")


@pytest.mark.parametrize("method", ["spawn", "forkserver"])
def test_workers_exit_when_their_actor_is_killed(tmp_path, method):
    actor = _start_actor(tmp_path, f"actor.start_method={method}")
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


def test_a_process_of_several_workers_runs_them_all_and_is_restarted_whole(tmp_path):
    """actor.envs_per_process=2 with 4 workers: two processes, every worker started once in them; a
    SIGKILL of one process stops its two workers, the actor starts that process again (both come back)
    and the other process is untouched; the actor then stops cleanly."""
    log = tmp_path / "actor.log"
    actor = start(
        [script("der-actor"), str(REPO / "configs" / "point-insertion.yaml"), "--run-id", "groups",
         "--workers", "4", "--set", "actor.envs_per_process=2",
         "--set", f"bus.hub=tcp/127.0.0.1:{free_port()}", "--set", f"out_dir={tmp_path}"],
        log,
    )  # fmt: skip
    try:
        every = lambda: all(f"worker {i} started" in log.read_text() for i in range(4))  # noqa: E731
        wait_for(lambda: len(worker_pids(actor.pid)) == 2 and every(), 60, "two processes of two workers")
        first, second = worker_pids(actor.pid)
        assert log.read_text().count(" started (incarnation") == 4
        os.kill(first, signal.SIGKILL)
        restarted = lambda: (len(pids := worker_pids(actor.pid)) == 2 and first not in pids  # noqa: E731
                             and log.read_text().count(" started (incarnation") == 6)  # fmt: skip
        wait_for(restarted, 60, "the actor to start the killed process and its two workers again")
        assert second in worker_pids(actor.pid)
        assert re.search(r"process of workers (0-1|2-3) died \(exit code -9\); restarting", log.read_text())
    finally:
        if actor.poll() is None:
            actor.send_signal(signal.SIGTERM)
            actor.wait(timeout=30)
    assert actor.returncode == 0, log.read_text()[-3000:]
    assert log.read_text().count(" stopped (incarnation") == 4  # the four live workers, each cleanly
