"""A process of several workers (actor.envs_per_process): run_worker_group runs each worker in a thread
until the stop flag; one that fails or ends on its own stops its siblings and the process reports it
(exit 1), so the actor restarts the group whole. The workers here are stand-ins for ActorWorker (whose
env loop, sessions and all, the system test tests/system/test_actor_workers.py runs)."""

from __future__ import annotations

import threading

import pytest

import services.actor.worker as worker_mod
from shared.config import RunConfig

pytestmark = pytest.mark.unit


class _Worker:
    """Records how it was built; run() waits for stop, or fails or returns at once when told to."""

    made: list[dict] = []
    fail: set[int] = set()
    leave: set[int] = set()

    def __init__(self, cfg, actor_id, index, **kw):
        self.index = index
        _Worker.made.append({"index": index, **kw})

    def run(self, stop) -> None:
        if self.index in _Worker.fail:
            raise RuntimeError(f"worker {self.index} broke")
        if self.index in _Worker.leave:
            return
        assert stop.wait(10), "never stopped"


@pytest.fixture
def fake(monkeypatch):
    _Worker.made, _Worker.fail, _Worker.leave = [], set(), set()
    monkeypatch.setattr(worker_mod, "ActorWorker", _Worker)
    return _Worker


def _run(indices: list[int], stop: threading.Event) -> tuple[list[int], threading.Thread]:
    code: list[int] = []
    t = threading.Thread(
        target=lambda: code.append(worker_mod.run_worker_group(RunConfig(), "a", indices, stop, 1))
    )
    t.start()
    return code, t


def test_every_worker_runs_in_its_own_thread_sharing_the_process_until_stopped(fake) -> None:
    stop = threading.Event()
    code, t = _run([4, 5, 6], stop)
    threading.Timer(0.2, stop.set).start()
    t.join(10)
    assert code == [0]
    assert sorted(m["index"] for m in fake.made) == [4, 5, 6]
    assert all(m["shares_process"] and m["in_process"] and m["process_workers"] == 3 for m in fake.made)
    assert all(m["parent_pid"] == 1 for m in fake.made)


@pytest.mark.parametrize("how", ["fail", "leave"])
def test_one_worker_that_ends_on_its_own_stops_its_siblings_and_the_process_fails(fake, how) -> None:
    getattr(fake, how).add(5)
    stop = threading.Event()
    code, t = _run([4, 5, 6], stop)
    t.join(10)
    assert not t.is_alive() and code == [1]
    assert stop.is_set()  # the siblings were told to stop
