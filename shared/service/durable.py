"""When and where a service persists: its state directory, the WAL before every ack, periodic checkpoints.

Used by the replay shards and the pool; the file formats and the guarantees are in shared/service/persist.py.
"""

from __future__ import annotations

import logging
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np

from shared.config import RunConfig
from shared.protocol.messages import CheckpointInfo, CheckpointRequest, Message
from shared.protocol.wire import WireError
from shared.service.base import Service
from shared.service.persist import Restored, StateDir, tagged

Snapshot = Callable[[], tuple[dict[str, Any], dict[str, np.ndarray]]]


def state_dir(cfg: RunConfig, name: str) -> Path:
    """Where service `name` ("replay-0", "pool-0") of a run keeps its checkpoints and WAL."""
    return cfg.run_dir / "state" / name


class Durability:
    """One service's persistence: `start(restore)`, `log` before acking, `tick` for fsync and checkpoints."""

    def __init__(self, cfg: RunConfig, name: str, snapshot: Snapshot, log: logging.Logger):
        p = cfg.persist
        self.cfg = p
        self.name = name
        self.snapshot = snapshot
        self.log = log
        self.dir = StateDir(state_dir(cfg, name), name, keep=p.keep, fsync_s=p.wal_fsync_s)
        self._last_checkpoint = time.monotonic()
        self.restored: dict[str, Any] | None = None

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

    def log_record(self, tag: bytes, payload: bytes) -> None:
        self.dir.log(tagged(tag, payload))

    def log_records(self, tag: bytes, payloads: list[bytes]) -> None:
        """Log a burst of accepted messages in one write (before acking any of them)."""
        if payloads:
            self.dir.log_tagged([(tag, p) for p in payloads])

    def tick(self, now: float) -> bool:
        """fsync the WAL when due; start a periodic (or WAL-size) checkpoint when due. True if it did."""
        self.dir.maybe_sync(now)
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
        return {
            "dir": str(d.dir),
            "wal_generation": d.generation,
            "wal_bytes": d.wal_bytes,
            "checkpoints_written": d.checkpoints_written,
            "checkpoint_errors": d.checkpoint_errors,
            "last_checkpoint": d.last_checkpoint,
            "restored": self.restored,
        }

    def close(self) -> None:
        self.dir.close()


class DurableService(Service):
    """A service with a Durability (`self.durable`, None when persist.enabled is false): answers the
    checkpoint query, checkpoints at stop, closes its state directory."""

    durable: Durability | None = None

    def on_checkpoint(self, payload: bytes, query: Any) -> Message:
        self.decode(payload, CheckpointRequest)
        if self.durable is None:
            raise WireError("persist.enabled", "persistence is off in this run")
        self.durable.checkpoint(wait=True)
        return CheckpointInfo(**self.durable.dir.last_checkpoint)

    def durable_tick(self) -> bool:
        return self.durable.tick(time.monotonic()) if self.durable is not None else False

    def finish(self) -> None:
        if self.durable is not None:
            self.durable.checkpoint(wait=True)

    def close(self) -> None:
        try:
            super().close()
        finally:
            if self.durable is not None:
                self.durable.close()
