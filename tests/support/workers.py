"""An actor worker in a thread of the test, against real services on loopback."""

from __future__ import annotations

import contextlib
import threading
from collections.abc import Iterator

from services.actor.worker import ActorWorker
from shared.config import RunConfig
from shared.protocol.keys import Keys
from tests.support.cluster import alive, client_session
from tests.support.waiting import wait_for


@contextlib.contextmanager
def worker_thread(cfg: RunConfig, index: int = 0) -> Iterator[tuple[ActorWorker, list[BaseException]]]:
    """An actor worker (env loop, sender, weights sync) in a thread; stopped and joined on exit."""
    worker = ActorWorker(cfg, "0", index)
    stop, errors = threading.Event(), []

    def _run() -> None:
        try:
            worker.run(stop)
        except BaseException as e:  # the test asserts there is none
            errors.append(e)

    th = threading.Thread(target=_run, name=f"worker-{index}", daemon=True)
    th.start()
    try:
        with client_session(cfg) as session:  # its token comes after its stats queryable
            wait_for(lambda: errors or alive(session, Keys(cfg.run_id), "worker", worker.sender_id), 20.0)
        assert not errors, errors
        yield worker, errors
    finally:
        stop.set()
        th.join(timeout=15)
        assert not th.is_alive(), "the worker did not stop"
