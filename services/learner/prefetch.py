"""The learner's helper thread: sample replies decoded, validated and normalised, and priorities sent,
off the training thread.

The learner's main thread spends its time in torch, which releases the GIL inside each op. Meanwhile this
thread decodes and validates each reply (msgpack, the array checks, one copy of the packed rows into
writable memory), normalises its observations with a frozen snapshot of the normaliser, and encodes and
publishes the priority updates the main thread hands it. The main thread gets batches ready to train
on. Zenoh's callback only enqueues (ZENOH.md); the end-of-replies marker follows its query's replies
through the same queue, so the learner never counts a query done before its batch is in the inbox.
"""

from __future__ import annotations

import logging
import queue
import threading
from collections.abc import Callable
from typing import Any

import numpy as np
import zenoh

from shared.bus import Inbox, payload_bytes, payload_size
from shared.messages import Empty, ErrorReply, Message, PriorityUpdate, RunSpec, SampleBatch, decode_message
from shared.wire import WireError

log = logging.getLogger("der.learner.prefetch")
_EXPECT = (SampleBatch, Empty, ErrorReply)
_DONE = object()
_STOP = object()

# What the helper hands the inbox for each reply: (outcome, message, columns). "ok": a SampleBatch (with
# its columns, observations normalised), an Empty or an ErrorReply (columns None); "rejected": the
# WireError of a reply that failed validation; "failed": the reason a query failed (timeout, nobody).
Decoded = tuple[str, Any, dict[str, np.ndarray] | None]
Normalize = Callable[[np.ndarray], np.ndarray]


def decode_reply(reply: Any, spec: RunSpec, max_bytes: int, normalize: Normalize) -> Decoded:
    """One sample query reply as a Decoded outcome (never raises for a bad reply)."""
    if reply.ok is None:
        return "failed", payload_bytes(reply.err), None
    try:
        msg: Message = decode_message(payload_bytes(reply.ok), _EXPECT, spec, max_bytes)
    except WireError as e:
        return "rejected", e, None
    if not isinstance(msg, SampleBatch):
        return "ok", msg, None
    cols = dict(msg.columns)
    cols["obs"] = normalize(cols["obs"])
    cols["next_obs"] = normalize(cols["next_obs"])
    return "ok", msg, cols


class LearnerHelper:
    """The thread: replies in (through `handler()`), (`tag`, Decoded) and `done_tag` markers out into
    `inbox`; priority updates out through `send_priorities`. `normalize` is replaced (never mutated) by
    the main thread whenever the normaliser's statistics change."""

    def __init__(self, inbox: Inbox, spec: RunSpec, max_bytes: int, normalize: Normalize, tag: str,
                 done_tag: str, name: str):  # fmt: skip
        self._q: queue.SimpleQueue[Any] = queue.SimpleQueue()
        self._inbox, self._spec, self._max_bytes = inbox, spec, max_bytes
        self.normalize = normalize
        self._tag, self._done_tag = tag, done_tag
        self.decoded = 0
        self.priority_errors = 0
        self._thread = threading.Thread(target=self._run, name=name, daemon=True)
        self._thread.start()

    def handler(self, query_id: int) -> zenoh.handlers.Callback:
        """The reply handler of sample query `query_id` (runs on Zenoh's thread: it only enqueues). Its
        end marker reaches the inbox as (`done_tag`, query_id)."""
        q = self._q
        return zenoh.handlers.Callback(q.put, lambda: q.put((_DONE, query_id)), indirect=False)

    def send_priorities(
        self, pub: Any, shard: int, indices: np.ndarray, uids: np.ndarray, td: np.ndarray
    ) -> None:
        """Publish a PriorityUpdate on `pub` from the thread (the arrays must not change afterwards)."""
        self._q.put((pub, shard, indices, uids, td))

    def _run(self) -> None:
        q, inbox = self._q, self._inbox
        while True:
            item = q.get()
            if item is _STOP:
                return
            if type(item) is tuple:
                if item[0] is _DONE:
                    inbox.put(self._done_tag, item[1], control=True)
                else:
                    self._publish(*item)
            else:
                size = payload_size(item)
                inbox.put(
                    self._tag, decode_reply(item, self._spec, self._max_bytes, self.normalize), nbytes=size
                )
                self.decoded += 1

    def _publish(self, pub: Any, shard: int, indices: np.ndarray, uids: np.ndarray, td: np.ndarray) -> None:
        try:
            pub.put(PriorityUpdate(shard_id=shard, indices=indices, uids=uids, priorities=td).encode())
        except Exception as e:  # a publisher closed at shutdown; a lost update only leaves old priorities
            self.priority_errors += 1
            log.debug("priority update to shard %d not sent: %s", shard, e)

    def close(self, timeout_s: float = 2.0) -> None:
        self._q.put(_STOP)
        self._thread.join(timeout_s)
