"""Actor service: supervises N env workers (spawned processes, or threads in-process), restarts
workers that die, holds the actor's liveliness token and answers stats."""

from __future__ import annotations

import multiprocessing as mp
import os
import threading
import time
from typing import Any

from services.actor.stop_flag import StopFlag
from services.actor.worker import ActorWorker, worker_process_main
from shared.config import RunConfig
from shared.protocol.messages import RunSpec
from shared.service.base import Service

RESTART_BACKOFF_S = 1.0
KILL_GRACE_S = 3.0  # after a worker's SIGTERM, before its SIGKILL


class ActorService(Service):
    role = "actor"

    def __init__(self, cfg: RunConfig, spec: RunSpec, actor_id: str = "0", use_threads: bool = False,
                 log_level: str = "INFO"):  # fmt: skip
        super().__init__(cfg, actor_id, spec)
        self.use_threads = use_threads
        self.log_level = log_level
        self._ctx = mp.get_context("spawn")  # ZENOH.md: never fork once a session exists
        # One stop flag per worker life, never waiting on the worker (services/actor/stop_flag.py).
        self._stops: dict[int, Any] = {}
        self._workers: dict[int, Any] = {}
        self._started_at: dict[int, float] = {}
        self.restarts = 0
        self._last_check = 0.0

    def _start_worker(self, i: int) -> None:
        stop = self._stops[i] = threading.Event() if self.use_threads else StopFlag(self._ctx)
        if self.use_threads:
            w = threading.Thread(
                target=ActorWorker(self.cfg, self.instance, i).run, args=(stop,),
                name=f"actor-{self.instance}-w{i}", daemon=True,
            )  # fmt: skip
        else:
            w = self._ctx.Process(
                target=worker_process_main,
                args=(self.cfg.model_dump_json(), self.instance, i, stop, self.log_level, os.getpid()),
                name=f"der-actor-{self.instance}-w{i}",
            )
        w.start()
        self._workers[i] = w
        self._started_at[i] = time.monotonic()

    def setup(self) -> None:
        for i in range(self.cfg.actor.workers):
            self._start_worker(i)

    def tick(self) -> bool:
        now = time.monotonic()
        if now - self._last_check < 0.5:
            return False
        self._last_check = now
        for i, w in list(self._workers.items()):
            if not w.is_alive() and now - self._started_at[i] >= RESTART_BACKOFF_S:
                code = getattr(w, "exitcode", None)
                self.log.warning("worker %d died (exit code %s); restarting", i, code)
                self.restarts += 1
                self._start_worker(i)
        return False

    def close(self) -> None:
        # Workers are stopped here, not in finish(), so an error in the loop cannot leak processes.
        self._stop_workers_and_join()
        super().close()

    def _stop_workers_and_join(self) -> None:
        for i, w in self._workers.items():
            if w.is_alive():
                self._stops[i].set()
        # Processes end one after another on a small machine: a deadline that grows with them.
        deadline = time.monotonic() + 4.0 + 0.2 * len(self._workers)
        for w in self._workers.values():
            w.join(timeout=max(0.1, deadline - time.monotonic()))
        late = [(i, w) for i, w in self._workers.items() if w.is_alive() and not self.use_threads]
        for i, w in late:
            self.log.warning("worker %d did not stop in time; terminating", i)
            w.terminate()  # its SIGTERM handler sets its stop event: a last chance to flush and close
        grace = time.monotonic() + KILL_GRACE_S
        for i, w in late:
            w.join(timeout=max(0.1, grace - time.monotonic()))
            if w.is_alive():  # stuck (in a native call, say): killed, so the actor never hangs on it
                self.log.warning("worker %d still running %.0f s after SIGTERM; killing it", i, KILL_GRACE_S)
                w.kill()
                w.join(timeout=5.0)

    def stats(self) -> dict[str, Any]:
        return {
            **super().stats(),
            "workers": len(self._workers),
            "workers_alive": sum(w.is_alive() for w in self._workers.values()),
            "restarts": self.restarts,
        }
