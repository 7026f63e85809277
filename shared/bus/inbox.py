"""A service's inbox: Zenoh callbacks only enqueue here (bounded in bytes, drops counted); the service's own
thread drains it. `reply_handler` turns query replies into inbox items.
"""

from __future__ import annotations

import threading
from collections import deque
from typing import Any

import zenoh

from shared.bus.session import payload_size


class Inbox:
    """Queue filled by Zenoh callbacks, drained by the service's own thread; bounded in items and bytes.

    Callbacks never block: a data item that would pass either bound is dropped and counted by tag
    (acknowledged senders resend it, a dropped query times out at its caller, telemetry loses a sample).
    Control items (`control=True`: the end-of-replies markers a service counts its in-flight queries
    by) are never dropped: losing one would leave that count wrong for good. They are tiny and one per
    query the service itself sent, so they cannot grow the queue without bound.
    """

    def __init__(self, max_items: int = 10_000, max_bytes: int = 256 * 1024 * 1024):
        if max_items < 1 or max_bytes < 1:
            raise ValueError(f"Inbox bounds must be >= 1, got max_items={max_items}, max_bytes={max_bytes}")
        self._q: deque[tuple[str, Any, int]] = deque()
        self.max_items = max_items
        self.max_bytes = max_bytes
        self.bytes = 0
        self.dropped = 0
        self.dropped_bytes = 0
        self.dropped_by_tag: dict[str, int] = {}
        self._lock = threading.Lock()
        # The doorbell: a raw lock, held while there is no news, released by a put. The service's thread
        # waits by acquiring it with a timeout: a C-level wait, unlike threading.Event, which builds a
        # Condition and a lock per wait (~40% of a shard's main-thread time per message when it waited
        # between messages). Not queue.SimpleQueue: on CPython 3.11 its get(timeout) waits forever once
        # a signal handler (SIGTERM's) runs past the deadline, which hung services at shutdown.
        self._bell = threading.Lock()
        self._bell.acquire()
        self._rung = False

    def put(self, tag: str, item: Any, nbytes: int | None = None, control: bool = False) -> bool:
        """Enqueue; False when the item was dropped (counted). `nbytes` defaults to its payload size.

        One item is always accepted into an empty queue, so a message as large as the byte bound passes.
        """
        size = 0 if control else (payload_size(item) if nbytes is None else int(nbytes))
        with self._lock:
            full = bool(self._q) and (len(self._q) >= self.max_items or self.bytes + size > self.max_bytes)
            accept = control or not full
            if accept:
                self._q.append((tag, item, size))
                self.bytes += size
                if not self._rung:
                    self._rung = True
                    self._bell.release()
            else:
                self.dropped += 1
                self.dropped_bytes += size
                self.dropped_by_tag[tag] = self.dropped_by_tag.get(tag, 0) + 1
        if accept:
            return True
        drop = getattr(item, "drop", None)
        if drop is not None:
            drop()  # a query: finalise it now so its caller is not left waiting for the timeout
        return False

    def _pop(self) -> tuple[str, Any] | None:
        with self._lock:
            if not self._q:
                return None
            tag, item, size = self._q.popleft()
            self.bytes -= size
            return tag, item

    def get(self, timeout: float) -> tuple[str, Any] | None:
        """The oldest item, waiting up to `timeout` s for one (0: do not wait); None when there is none
        (a wait may also end early with None: a bell rung for items already taken)."""
        got = self._pop()
        if got is not None or timeout <= 0:
            return got
        if self._bell.acquire(timeout=timeout):
            with self._lock:
                self._rung = False
            return self._pop()
        return None

    def drain(self, first: tuple[str, Any], limit: int) -> list[tuple[str, Any]]:
        """`first` and then whatever is queued now, oldest first, `limit` items at most (no waiting)."""
        out = [first]
        with self._lock:
            q = self._q
            while q and len(out) < limit:
                tag, item, size = q.popleft()
                self.bytes -= size
                out.append((tag, item))
        return out

    def __len__(self) -> int:
        return len(self._q)

    def stats(self) -> dict[str, Any]:
        return {
            "items": len(self._q),
            "bytes": self.bytes,
            "dropped": self.dropped,
            "dropped_bytes": self.dropped_bytes,
            "dropped_by_tag": dict(self.dropped_by_tag),
        }


def reply_handler(inbox: Inbox, tag: str, done_tag: str | None = None) -> zenoh.handlers.Callback:
    """Handler of a query's replies: each goes into `inbox` under `tag`, then (a control item, never
    dropped) `done_tag` when the query is over. `indirect=False`: the callback runs on Zenoh's own thread,
    which is safe because it only enqueues; zenoh-python's default starts a Python thread per query
    (1.4 ms per learner request against 0.1 ms, bench/bench_learner.py)."""
    done = (lambda: inbox.put(done_tag, None, control=True)) if done_tag else None
    return zenoh.handlers.Callback(lambda r: inbox.put(tag, r), done, indirect=False)
