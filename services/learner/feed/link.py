"""The learner's side of its feeder process (feeder.py): start it, talk to it over its pipes, stop it.

The training thread reads the feeder's pipes itself (`batches`, `control`, `wait`): a batch goes from
the pipe to the update with no thread in between. A reader thread that forwarded each message into the
inbox cost a GIL hand-over per batch while the training thread was mid-update (docs/benchmarks.md).
Batches come and slots go back as 8-byte records (records.py); the rest as pickled messages.
"""

from __future__ import annotations

import contextlib
import logging
import multiprocessing as mp
import os
import time
from collections.abc import Iterator
from multiprocessing.connection import wait as wait_connections
from typing import Any

from services.learner.feed.feeder import FeedSlots, feeder_main
from services.learner.feed.records import RecordReader, RecordWriter, pack_returned, unpack_ready
from shared.config import RunConfig
from shared.protocol.messages import RunSpec

FEEDER_START_S = 60.0  # the feeder process must report ready within this (imports, its session)
FEEDER_STOP_S = 3.0
EXITED = ("exit",)  # what `messages` yields once the feeder's pipe is closed


class FeederDied(RuntimeError):
    """The feeder process exited or failed: the learner stops with an error (der run restarts it)."""


class FeederLink:
    """A started feeder process, its shared-memory slots and both pipes."""

    def __init__(self, cfg: RunConfig, spec: RunSpec, name: str):
        lc = cfg.learner
        self.log = logging.getLogger(f"der.learner.{name}")
        # Enough slots for every query in flight, as many batches ready, and queries given up on a shard
        # that left (their slots stay reserved until the query times out).
        n_slots = 3 * lc.requests_in_flight + 1
        self.slots = FeedSlots(n_slots, lc.train_batch_size, spec.obs_dim, spec.act_dim)
        ctx = mp.get_context("spawn")  # ZENOH.md: never fork once a session exists
        self._in, to_trainer = ctx.Pipe(duplex=False)
        from_trainer, self._out = ctx.Pipe(duplex=False)
        ready_in, ready_out = ctx.Pipe(duplex=False)
        returned_in, returned_out = ctx.Pipe(duplex=False)
        level = logging.getLevelName(logging.getLogger().getEffectiveLevel())
        self.proc = ctx.Process(
            target=feeder_main,
            args=(cfg.model_dump_json(), spec, self.slots.name, n_slots, to_trainer, from_trainer,
                  ready_out, returned_in, os.getpid(), level),
            name=f"der-{name}-feeder", daemon=True,
        )  # fmt: skip
        try:
            self.proc.start()
        except BaseException:
            self.slots.close()
            raise
        for end in (to_trainer, from_trainer, ready_out, returned_in):
            end.close()
        self._ready, self._returned = RecordReader(ready_in), RecordWriter(returned_out)
        self._open = True  # the control pipe
        self._ready_open = True
        self._started_at = time.monotonic()
        self._is_ready = False

    def wait_ready(self) -> None:
        """Wait for the feeder's first message (it has imported and opened its session); a FeederDied,
        after stopping it, when it failed or took longer than FEEDER_START_S. The process starts in
        the constructor, so whatever the learner does between the two overlaps with its start."""
        if self._is_ready:
            return
        try:
            if not self._in.poll(max(0.0, FEEDER_START_S - (time.monotonic() - self._started_at))):
                raise FeederDied(f"the feeder process did not start within {FEEDER_START_S:.0f} s")
            try:
                first = self._in.recv()
            except EOFError:
                raise FeederDied(f"the feeder process exited at start (code {self.exited()})") from None
            if first[0] != "ready":
                raise FeederDied(f"the feeder process failed at start: {first[-1]}")
        except BaseException:
            self.stop()
            raise
        self._is_ready = True
        self.log.info("feeder process ready %.1f s after its start", time.monotonic() - self._started_at)

    def send(self, *msg: Any) -> str | None:
        """Send one message; the reason when the pipe is broken (the feeder died), else None."""
        try:
            self._out.send(msg)
        except (OSError, ValueError) as e:
            return self.describe_exit(f"its pipe: {e}")
        return None

    def batches(self) -> list[tuple[int, int, int]] | None:
        """The batches posted since the last look, as (slot, rows, shard), without waiting; None once
        (then []) when the feeder's end is closed."""
        if not self._ready_open:
            return []
        try:
            records = self._ready.take()
        except OSError:
            records = None
        if records is None:
            self._ready_open = False
            return None
        return [unpack_ready(r) for r in records]

    def give_back(self, slot: int, done: bool) -> str | None:
        """Hand a slot back (done: its |TD| is written, send it as priorities); the reason when the pipe is
        broken (the feeder died), else None."""
        try:
            self._returned.put(pack_returned(slot, done))
        except OSError as e:
            return self.describe_exit(f"its pipe: {e}")
        return None

    def control(self, limit: int) -> Iterator[tuple[Any, ...]]:
        """The control messages already waiting on the pipe, `limit` at most, without waiting; EXITED
        once (and nothing after it) when the feeder's end is closed."""
        conn = self._in
        for _ in range(limit):
            if not self._open or not conn.poll():
                return
            try:
                msg = conn.recv()
            except (EOFError, OSError):
                self._open = False
                msg = EXITED
            yield msg

    def wait(self, timeout: float) -> bool:
        """Wait up to `timeout` s for a batch or a message; True when one (or a pipe's end) is there."""
        waits: list[Any] = [
            c for c, is_open in ((self._in, self._open), (self._ready, self._ready_open)) if is_open
        ]
        return bool(waits) and bool(wait_connections(waits, timeout))

    def exited(self) -> int | None:
        """The feeder's exit code (None while it runs), after reaping it."""
        self.proc.join(1.0)
        return self.proc.exitcode

    def describe_exit(self, detail: str = "") -> str:
        return f"the feeder process exited (code {self.exited()}{'; ' + detail if detail else ''})"

    def stop(self) -> None:
        """Ask it to stop, wait, terminate it if it will not; free the slots."""
        with contextlib.suppress(OSError, ValueError):
            self._out.send(("stop",))
        self.proc.join(FEEDER_STOP_S)
        if self.proc.is_alive():
            self.log.warning("the feeder did not stop within %.0f s; terminating it", FEEDER_STOP_S)
            self.proc.terminate()
            self.proc.join(FEEDER_STOP_S)
        self._open = self._ready_open = False
        for conn in (self._out, self._in, self._ready, self._returned):
            conn.close()
        self.slots.close()
