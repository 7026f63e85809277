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

# What a forkserver imports once, before it forks a worker: what a worker process spends its memory on.
FORKSERVER_PRELOAD = ["services.actor.worker", "shared.envs"]

RESTART_BACKOFF_S = 1.0
KILL_GRACE_S = 3.0  # after a worker's SIGTERM, before its SIGKILL


def worker_context(method: str) -> Any:
    """The multiprocessing context worker processes start in. Never fork: the actor holds a Zenoh session
    (ZENOH.md). A forkserver is a fresh interpreter (started by fork + exec, as a subprocess) that never
    opens a session; it imports FORKSERVER_PRELOAD once, and forks each worker from that clean state."""
    ctx = mp.get_context(method)
    if method == "forkserver":
        ctx.set_forkserver_preload(FORKSERVER_PRELOAD)
    return ctx


class ActorService(Service):
    role = "actor"

    def __init__(self, cfg: RunConfig, spec: RunSpec, actor_id: str = "0", use_threads: bool = False,
                 log_level: str = "INFO"):  # fmt: skip
        super().__init__(cfg, actor_id, spec)
        self.use_threads = use_threads
        self.log_level = log_level
        self._ctx = worker_context(cfg.actor.start_method)
        # One stop flag per worker life, never waiting on the worker (services/actor/stop_flag.py).
        self._stops: dict[int, Any] = {}
        self._workers: dict[int, Any] = {}
        self._started_at: dict[int, float] = {}
        self._members: dict[int, list[int]] = {}  # worker process (or thread) -> its workers' indices
        self.restarts = 0
        self._last_check = 0.0

    def _label(self, g: int) -> str:
        m = self._members[g]
        return str(m[0]) if len(m) == 1 else f"process of workers {m[0]}-{m[-1]}"

    def _groups(self) -> list[list[int]]:
        """The worker indices of each worker process (thread workers: one each)."""
        n, k = self.cfg.actor.workers, 1 if self.use_threads else self.cfg.actor.envs_per_process
        return [list(range(g, min(n, g + k))) for g in range(0, n, k)]

    def _start_worker(self, g: int) -> None:
        """Start worker process (or thread) g, which runs the workers self._members[g]."""
        stop = self._stops[g] = threading.Event() if self.use_threads else StopFlag(self._ctx)
        members = self._members[g]
        if self.use_threads:
            w = threading.Thread(
                target=ActorWorker(self.cfg, self.instance, members[0]).run, args=(stop,),
                name=f"actor-{self.instance}-w{members[0]}", daemon=True,
            )  # fmt: skip
        else:
            w = self._ctx.Process(
                target=worker_process_main,
                args=(self.cfg.model_dump_json(), self.instance, members, stop, self.log_level, os.getpid()),
                name=f"der-actor-{self.instance}-w{'-'.join(map(str, members[:1] + members[1:][-1:]))}",
            )
        w.start()
        self._workers[g] = w
        self._started_at[g] = time.monotonic()

    def setup(self) -> None:
        self._members = dict(enumerate(self._groups()))
        for g in self._members:
            self._start_worker(g)

    def tick(self) -> bool:
        now = time.monotonic()
        if now - self._last_check < 0.5:
            return False
        self._last_check = now
        for g, w in list(self._workers.items()):
            if not w.is_alive() and now - self._started_at[g] >= RESTART_BACKOFF_S:
                code = getattr(w, "exitcode", None)
                self.log.warning("worker %s died (exit code %s); restarting", self._label(g), code)
                self.restarts += 1
                self._start_worker(g)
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
            self.log.warning("worker %s did not stop in time; terminating", self._label(i))
            w.terminate()  # its SIGTERM handler sets its stop event: a last chance to flush and close
        grace = time.monotonic() + KILL_GRACE_S
        for i, w in late:
            w.join(timeout=max(0.1, grace - time.monotonic()))
            if w.is_alive():  # stuck (in a native call, say): killed, so the actor never hangs on it
                self.log.warning("worker %s still running %.0f s after SIGTERM; killing it", self._label(i),
                                 KILL_GRACE_S)  # fmt: skip
                w.kill()
                w.join(timeout=5.0)

    def stats(self) -> dict[str, Any]:
        return {
            **super().stats(),
            "workers": sum(len(m) for m in self._members.values()),
            "workers_alive": sum(len(self._members[g]) for g, w in self._workers.items() if w.is_alive()),
            "worker_processes": 0 if self.use_threads else len(self._workers),
            "restarts": self.restarts,
        }
