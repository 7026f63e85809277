"""When and where a service persists: its state directory, the WAL before every ack, periodic checkpoints.

Used by the replay shards and the pool; the file formats and the guarantees are in shared/service/persist.py.
"""

from __future__ import annotations

import logging
import time
from collections import Counter
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np

from shared.config import RunConfig
from shared.protocol.messages import CheckpointInfo, CheckpointRequest, ErrorReply, Message, RunSpec
from shared.protocol.wire import WireError
from shared.service.base import DEFERRED, Deferred, Service
from shared.service.persist import Restored, StateDir

Snapshot = Callable[[], tuple[dict[str, Any], dict[str, np.ndarray]]]


def state_dir(cfg: RunConfig, name: str) -> Path:
    """Where service `name` ("replay-0", "pool-0") of a run keeps its checkpoints and WAL."""
    return cfg.run_dir / "state" / name


def run_relative(run_dir: Path, path: str | Path) -> str:
    """`path` relative to the run's directory (its name alone if outside it): what replies and stats
    say, never the host's own paths."""
    p = Path(path)
    try:
        return str(p.relative_to(run_dir))
    except ValueError:
        return p.name


class Durability:
    """One service's persistence: `start(restore)`, `log` before acking, `tick` for fsync and checkpoints."""

    def __init__(self, cfg: RunConfig, name: str, snapshot: Snapshot, log: logging.Logger):
        p = cfg.persist
        self.cfg = p
        self.name = name
        self.run_dir = cfg.run_dir
        self.snapshot = snapshot
        self.log = log
        self.dir = StateDir(state_dir(cfg, name), name, keep=p.keep, fsync_s=p.wal_fsync_s)
        self._last_checkpoint = time.monotonic()
        self.restored: dict[str, Any] | None = None
        # While the WAL cannot be written or synced: why, since when (wall clock) and which; else None.
        self.failing: dict[str, Any] | None = None
        self._failing_since = 0.0
        self.errors: Counter[str] = Counter()  # failed WAL writes and fsyncs

    def start(self, restore: bool) -> Restored | None:
        """Restore (when asked and there is state) or begin a fresh, empty state directory.

        Without `restore`, existing state is never overwritten: FileExistsError says to restore it.
        """
        if restore and self.dir.has_state():
            r = self.dir.restore()
            self.restored = r.summary()
            return r
        if restore:
            self.log.info("nothing to restore in %s; starting fresh", self.dir.dir)
        self.dir.start_fresh()
        return None

    def log_record(self, tag: bytes, payload: bytes) -> bool:
        """Log one accepted message before acking it; False when the write failed (see log_records)."""
        return self.log_records(tag, [payload])

    def log_records(self, tag: bytes, payloads: list[bytes]) -> bool:
        """Log a burst of accepted messages in one write, before the caller stores, marks or acks any of
        them. False when the write failed (a full disk, EIO): nothing of the burst is in the log (the
        writer cut it back), the caller must neither store nor ack it (its senders resend it later), and
        the failure is counted, said once and kept in `failing` until a write succeeds again."""
        if not payloads:
            return True
        try:
            self.dir.log_tagged([(tag, p) for p in payloads])
        except OSError as e:
            self._failed("write", e)
            return False
        self._recovered("write")
        return True

    def _failed(self, what: str, e: OSError) -> None:
        self.errors[what] += 1
        reason = f"WAL {what} failed: {e.strerror or e}"
        if self.failing is None:
            self.log.error("%s in %s: not acknowledging new data until it succeeds again (reads go on)",
                           reason, self.dir.dir)  # fmt: skip
            self.failing = {"reason": reason, "since": time.time(), "what": what}
            self._failing_since = time.monotonic()

    def _recovered(self, what: str) -> None:
        if self.failing is not None and self.failing["what"] == what:
            self.log.warning("WAL %s works again after %.1f s (%s)", what,
                             time.monotonic() - self._failing_since, self.failing["reason"])  # fmt: skip
            self.failing = None

    def tick(self, now: float) -> bool:
        """fsync the WAL when due; start a periodic (or WAL-size) checkpoint when due. True if it did.
        A failed fsync is counted and said (the records stay due for the next one), never raised."""
        try:
            synced = self.dir.maybe_sync(now)
        except OSError as e:
            self._failed("fsync", e)
        else:
            if synced:
                self._recovered("fsync")
        if self.dir.busy:
            return False
        every = self.cfg.checkpoint_every_s
        due = (every is not None and now - self._last_checkpoint >= every) or (
            self.dir.wal_bytes >= self.cfg.checkpoint_wal_bytes
        )
        if not due:
            return False
        self.checkpoint(wait=False)
        return True

    def checkpoint(self, wait: bool) -> Path:
        meta, arrays = self.snapshot()
        self._last_checkpoint = time.monotonic()
        path = self.dir.checkpoint(meta, arrays, wait=wait)
        if wait:
            self.log.info("checkpoint %s written (%s)", path.name, self.dir.last_checkpoint)
        return path

    def stats(self) -> dict[str, Any]:
        d = self.dir
        last = d.last_checkpoint
        return {
            "dir": run_relative(self.run_dir, d.dir),
            "wal_generation": d.generation,
            "wal_bytes": d.wal_bytes,
            "checkpoints_written": d.checkpoints_written,
            "checkpoint_errors": d.checkpoint_errors,
            "wal_write_errors": self.errors["write"],
            "wal_fsync_errors": self.errors["fsync"],
            "failing": self.failing,
            "last_checkpoint": last and {**last, "path": run_relative(self.run_dir, last["path"])},
            "restored": self.restored,
        }

    def close(self) -> None:
        self.dir.close()


class DurableService(Service):
    """A service with a Durability (`self.durable`, None when persist.enabled is false): answers the
    checkpoint query, checkpoints at stop, closes its state directory.

    A checkpoint query costs the service's thread only the snapshot: the file is written in the
    background and the query answered from `durable_tick` once it is on disk. Queries start one
    checkpoint per CHECKPOINT_QUERY_EVERY_S at most (one that comes sooner waits for the next, and all
    that wait share it), at most CHECKPOINT_QUERIES_WAITING wait (more are refused), and the reply names
    the file relative to the run's directory, never by the host's paths.
    """

    durable: Durability | None = None
    CHECKPOINT_QUERY_EVERY_S = 5.0
    CHECKPOINT_QUERIES_WAITING = 16

    def __init__(self, cfg: RunConfig, instance: str, spec: RunSpec):
        super().__init__(cfg, instance, spec)
        self._ckpt_waiting: list[Any] = []  # queries for the next checkpoint
        self._ckpt_writing: tuple[int, list[Any]] | None = None  # (generation, queries) being written
        self._ckpt_next_at = 0.0  # monotonic: when the next checkpoint for queries may start

    def on_checkpoint(self, payload: bytes, query: Any) -> Message | Deferred:
        self.decode(payload, CheckpointRequest)
        if self.durable is None:
            raise WireError("persist.enabled", "persistence is off in this run")
        if len(self._ckpt_waiting) >= self.CHECKPOINT_QUERIES_WAITING:
            raise WireError("checkpoint_request", f"busy: {len(self._ckpt_waiting)} checkpoint queries "
                            f"wait already (at most {self.CHECKPOINT_QUERIES_WAITING})")  # fmt: skip
        self._ckpt_waiting.append(query)
        self.counters["checkpoint_queries"] += 1
        return DEFERRED

    def _serve_checkpoint_queries(self, now: float) -> bool:
        """Answer the queries whose checkpoint is on disk; start the next for those waiting when due."""
        d = self.durable
        if d is None or d.dir.busy:
            return False
        worked = self._answer_written()
        if self._ckpt_waiting and now >= self._ckpt_next_at:
            queries, self._ckpt_waiting = self._ckpt_waiting, []
            d.checkpoint(wait=False)
            self._ckpt_writing = (d.dir.generation, queries)
            self._ckpt_next_at = now + self.CHECKPOINT_QUERY_EVERY_S
            self.counters["checkpoints_for_queries"] += 1
            worked = True
        return worked

    def _answer_written(self) -> bool:
        """Answer the queries of the checkpoint just written (the writer must be done)."""
        if self._ckpt_writing is None:
            return False
        gen, queries = self._ckpt_writing
        self._ckpt_writing = None
        self._answer(queries, self._checkpoint_info(gen))
        return True

    def _checkpoint_info(self, generation: int) -> Message:
        assert self.durable is not None  # noqa: S101
        last = self.durable.dir.last_checkpoint or {}
        if last.get("generation") != generation:
            why = f"checkpoint {generation} failed (its log says why); the WAL still holds all acked"
            return ErrorReply(field="checkpoint", reason=why)
        return CheckpointInfo(**{**last, "path": run_relative(self.cfg.run_dir, last["path"])})

    def _answer(self, queries: list[Any], reply: Message) -> None:
        body = reply.encode()
        for q in queries:
            try:
                self.reply(q, body)
            except Exception as e:  # the asker gave up (its query timed out): nothing to answer
                self.log.debug("checkpoint query not answered: %s", e)
            finally:
                q.drop()

    def durable_tick(self) -> bool:
        if self.durable is None:
            return False
        now = time.monotonic()
        return self._serve_checkpoint_queries(now) | self.durable.tick(now)

    def finish(self) -> None:
        """The last checkpoint; the queries still waiting get it (it holds all they asked for)."""
        if self.durable is not None:
            self.durable.dir.wait()
            self._answer_written()
            self.durable.checkpoint(wait=True)
            queries, self._ckpt_waiting = self._ckpt_waiting, []
            if queries:
                self._answer(queries, self._checkpoint_info(self.durable.dir.generation))

    def close(self) -> None:
        queries, self._ckpt_waiting = self._ckpt_waiting, []
        if self._ckpt_writing is not None:
            queries = [*self._ckpt_writing[1], *queries]
            self._ckpt_writing = None
        if queries:
            self._answer(queries, ErrorReply(field="checkpoint", reason="the service is stopping"))
        try:
            super().close()
        finally:
            if self.durable is not None:
                self.durable.close()
