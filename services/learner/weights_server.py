"""The learner's weights queryable, served on a thread of its own: a loop of weights queries costs the
training thread nothing (they used to be answered between its updates, from its inbox).

Zenoh's callback only hands the query to a bounded queue (callbacks must not work or block,
../docs/architecture.md); the server's thread decodes the request (bounded as every query is:
shared/protocol/msgpack_bounds.py) and answers from the latest weights the learner published: the
encoded Weights, or NotModified to a worker that has them already. A query that finds the queue full is
dropped unanswered (its asker times out and asks again) and counted (`weights_dropped`).
"""

from __future__ import annotations

import logging
import queue
import threading
from collections import Counter
from typing import Any

import zenoh

from shared.bus.session import payload_bytes
from shared.protocol.messages import ErrorReply, NotModified, RunSpec, WeightsRequest, decode_message
from shared.protocol.wire import WireError

QUEUE_LENGTH = 256  # queries waiting for the server's thread; more are dropped
POLL_S = 0.1  # how often an idle server looks whether it should stop


class WeightsServer:
    """Answers `key`'s weights queries from the weights last given to `publish`."""

    def __init__(self, session: zenoh.Session, key: str, spec: RunSpec, max_payload_bytes: int,
                 log: logging.Logger):  # fmt: skip
        self.spec, self.max_payload_bytes, self.log = spec, max_payload_bytes, log
        self._current: tuple[str, int, bytes] | None = None  # (incarnation, version, encoded Weights)
        self._queue: queue.Queue[Any] = queue.Queue(QUEUE_LENGTH)
        self._lock = threading.Lock()  # the counts: the callback and the thread both count
        self._counts: Counter[str] = Counter()
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._serve, name="der-weights", daemon=True)
        self._thread.start()
        self._queryable = session.declare_queryable(key, self._enqueue)

    def publish(self, incarnation: str, version: int, weights: bytes) -> None:
        """What the queries get from now on (one reference assignment: the thread sees old or new)."""
        self._current = (incarnation, version, weights)

    def counts(self) -> dict[str, int]:
        with self._lock:
            return dict(self._counts)

    def _count(self, name: str) -> int:
        with self._lock:
            self._counts[name] += 1
            return self._counts[name]

    def _enqueue(self, q: zenoh.Query) -> None:  # on Zenoh's thread: never blocks
        try:
            self._queue.put_nowait(q)
        except queue.Full:
            self._count("weights_dropped")
            q.drop()

    def _serve(self) -> None:
        while not self._stop.is_set():
            try:
                q = self._queue.get(timeout=POLL_S)
            except queue.Empty:
                continue
            try:
                q.reply(q.key_expr, self._answer(q))
            except Exception:  # the asker is gone, or the session closes: serve the next one
                self._count("errors.weights")
                self.log.debug("weights query not answered", exc_info=True)
            finally:
                q.drop()

    def _answer(self, q: zenoh.Query) -> bytes:
        try:
            req = decode_message(payload_bytes(q), (WeightsRequest,), self.spec, self.max_payload_bytes)
        except WireError as e:
            self._count("rejected")
            if self._count("rejected.weights") <= 20:
                self.log.warning("rejected weights message: %s", e)
            return ErrorReply(field=e.field, reason=e.reason).encode()
        assert isinstance(req, WeightsRequest)  # noqa: S101
        self._count("weights_requests")
        current = self._current
        if current is None:
            return ErrorReply(field="weights", reason="no weights published yet").encode()
        incarnation, version, weights = current
        if req.have_incarnation == incarnation and req.have_version >= version:
            return NotModified(incarnation=incarnation, version=version).encode()
        return weights

    def undeclare(self) -> None:
        """Undeclare, stop the thread; queries still queued are dropped unanswered (Service.close calls it:
        Service.declare)."""
        self._queryable.undeclare()
        self._stop.set()
        self._thread.join(timeout=5.0)
        while True:
            try:
                self._queue.get_nowait().drop()
            except queue.Empty:
                return
