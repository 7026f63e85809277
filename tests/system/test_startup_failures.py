"""A run that cannot work stops in seconds and says why (issue 6): `der run`'s checks refuse it before
any process starts, and the launcher stops every service when one fails before it declared its
liveliness token (restarts are only for services that crash after they started)."""

from __future__ import annotations

import contextlib
import os
import socket
import subprocess
import time
from collections.abc import Callable, Iterator
from pathlib import Path

import pytest

from der.run.launcher import Launcher, StartFailure
from shared.bus.liveness import LiveSet
from shared.bus.session import open_session
from shared.config import load_config
from shared.protocol.keys import Keys
from tests.support.paths import REPO
from tests.support.processes import script
from tests.support.waiting import free_port, wait_for

pytestmark = pytest.mark.system

PENDULUM = ["--set", "env.id=Pendulum-v1", "--set", "env.success=return_threshold",
            "--set", "env.return_threshold=-200"]  # fmt: skip


def _service_pids() -> set[int]:
    """Every der service or spawned worker process on this machine."""
    pids = set()
    for d in Path("/proc").iterdir():
        if not d.name.isdigit():
            continue
        try:
            cmd = (d / "cmdline").read_bytes().replace(b"\0", b" ")
        except OSError:
            continue
        if b"services." in cmd or b"multiprocessing.spawn" in cmd:
            pids.add(int(d.name))
    return pids


def _der_run(tmp_path: Path, *extra: str) -> tuple[subprocess.CompletedProcess, float]:
    t0 = time.monotonic()
    out = subprocess.run(
        [script("der"), "run", str(REPO / "configs" / "point-insertion.yaml"), "--out", str(tmp_path),
         "--set", f"bus.hub=tcp/127.0.0.1:{free_port()}", *extra],
        cwd=REPO, capture_output=True, text=True, timeout=120, stdin=subprocess.DEVNULL,
    )  # fmt: skip
    return out, time.monotonic() - t0


def test_der_run_without_any_way_to_demos_fails_fast_naming_the_ways_in(tmp_path):
    before = _service_pids()
    out, took = _der_run(tmp_path, *PENDULUM)  # the config's all_shots_all needs demos of Pendulum
    assert out.returncode == 2, out.stdout + out.stderr
    assert took < 30
    err = out.stderr
    assert "warning: env.kwargs success_reward" in err  # the point-insertion kwargs were dropped
    assert "no scripted demonstrator" in err and "Pendulum-v1" in err
    for way in ("der demo record --task Pendulum-v1 --policy", "der demo import", "replay.structure=none"):
        assert way in err, err
    assert "Traceback" not in err
    assert not any(tmp_path.iterdir()), "nothing may be started or written"
    assert _service_pids() - before == set()


def test_der_run_with_demo_files_of_another_task_fails_fast(tmp_path):
    out, took = _der_run(tmp_path, "--set", "demos.source=files", "--set", "demos.path=demos/peg-in-hole")
    assert out.returncode == 2 and took < 30, out.stdout + out.stderr
    assert "demos/peg-in-hole holds no demo of it" in out.stderr and "der demo record" in out.stderr


def test_der_run_check_validates_without_starting_anything(tmp_path):
    out, _ = _der_run(tmp_path, "--check")
    assert out.returncode == 0, out.stderr
    assert out.stdout.startswith("ok: der run") and "demos: 6 scripted demos" in out.stdout
    assert not any(tmp_path.iterdir())
    bad, _ = _der_run(tmp_path, "--check", "--set", "learner.learning_starts=300000")
    assert bad.returncode == 2 and "learner.learning_starts" in bad.stderr


def test_der_run_reports_a_busy_endpoint_in_one_line(tmp_path):
    with socket.socket() as busy:
        busy.bind(("127.0.0.1", 0))
        busy.listen()
        port = busy.getsockname()[1]
        out, took = _der_run(tmp_path, "--set", f"bus.listen=[tcp/127.0.0.1:{port}]")
    assert out.returncode == 1 and took < 30, out.stdout + out.stderr
    assert "error: bus: cannot open the Zenoh session" in out.stderr and "Traceback" not in out.stderr


@contextlib.contextmanager
def _launched(tmp_path: Path, *overrides: str) -> Iterator[tuple[Launcher, Callable[[], list[str]]]]:
    """A Launcher started on a config of its own, and a check() that feeds it the live tokens."""
    cfg = load_config(
        None, [*overrides, f"out_dir={tmp_path}", f"bus.hub=tcp/127.0.0.1:{free_port()}", "bus.lease_ms=2000"]
    )
    session = open_session(cfg.bus)
    keys = Keys(cfg.run_id)
    live = {role: LiveSet(session, keys, role) for role in ("pool", "replay", "learner", "actor")}
    launcher = Launcher(cfg, "INFO")
    try:
        launcher.start()
        yield launcher, lambda: launcher.check({role: ls.members() for role, ls in live.items()})
    finally:
        launcher.stop()
        for ls in live.values():
            ls.close()
        session.close()


def test_launcher_stops_every_service_when_one_fails_to_start(tmp_path):
    """The shards cannot preload demos (no demonstrator for Pendulum): the launcher, not its checks,
    must see them exit before their tokens appear, stop the others, and name the cause."""
    before = _service_pids()
    t0 = time.monotonic()
    with _launched(tmp_path, "env.id=Pendulum-v1", "replay.structure=one_shot_all") as (launcher, check):
        with pytest.raises(StartFailure) as failure:
            while time.monotonic() - t0 < 30:
                check()
                time.sleep(0.2)
        took = time.monotonic() - t0
    assert took < 30
    assert failure.value.name.startswith("replay-"), failure.value
    assert "failed to start" in failure.value.reason and "no scripted demonstrator" in failure.value.reason
    assert launcher.restarts == {}, "a service that never started must not be restarted"
    assert all(p.poll() is not None for p in launcher.procs.values())
    assert _service_pids() - before == set(), "service processes were left behind"
    assert os.path.isfile(failure.value.log)


def test_launcher_restarts_a_crashed_service_three_times_then_stops_the_run(tmp_path):
    """Restarts are for services that crash after they started: kill -9 of the pool (started) brings a
    new pool that starts again; the fourth crash ends the run with the reason."""
    events: list[str] = []
    overrides = ("replay.structure=none", "actor.workers=1", "learner.min_iter_time_s=1000")
    with _launched(tmp_path, *overrides) as (launcher, check):

        def started() -> bool:
            events.extend(check())
            return launcher.all_started()

        wait_for(started, 90, "every service to start")
        for n in range(1, 4):
            launcher.procs["pool"].kill()
            launcher.procs["pool"].wait()
            wait_for(
                lambda n=n: started() and launcher.restarts.get("pool") == n, 60, f"restart {n} of the pool"
            )
        launcher.procs["pool"].kill()
        launcher.procs["pool"].wait()
        with pytest.raises(StartFailure, match="crashed again after 3 restarts") as failure:
            wait_for(started, 30, "the fourth crash to stop the run")
    assert failure.value.name == "pool" and "killed by SIGKILL" in failure.value.reason
    assert [e.split(";")[0] for e in events] == ["pool crashed (exit code -9: killed by SIGKILL)"] * 3
    assert launcher.restarts == {"pool": 3}
