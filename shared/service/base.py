"""Service base: session, liveliness token, inbox, dispatch loop with error accounting, clean close.

A service declares subscriptions and queryables whose callbacks only enqueue into its Inbox; its own
thread (`run`) drains the inbox and calls the handler registered for each message's class, then `tick()`
for periodic work. A handler that raises WireError is counted as a rejected message and, for a query,
answered with an ErrorReply; any other exception is logged with its traceback and counted; the service
keeps serving.
"""

from __future__ import annotations

import logging
import os
import threading
import time
from collections import Counter
from collections.abc import Callable
from typing import Any

import zenoh

from shared.bus.inbox import Inbox
from shared.bus.session import blocking_publisher, open_session, payload_bytes
from shared.config import RunConfig
from shared.protocol.fast_codecs import encode_ack
from shared.protocol.keys import Keys
from shared.protocol.messages import (
    Done,
    Empty,
    ErrorReply,
    Message,
    RunSpec,
    Stats,
    StatsRequest,
    decode_message,
    peek_sender,
)
from shared.protocol.wire import WireError
from shared.service.resources import resident_mib

# Set by `der run` to its pid: a service it started stops by itself once that process is gone (killed
# with SIGKILL, say), instead of running on with nothing left to stop it.
SUPERVISOR_ENV = "DER_SUPERVISOR_PID"
SUPERVISOR_CHECK_S = 1.0


class StartRefused(RuntimeError):
    """A service refuses to start with what it was given (e.g. --resume with nothing to resume): its CLI
    exits 2 with the message, nothing started, as for a bad config."""


class Deferred:
    """What a query handler returns when it answers the query itself, now or later: dispatch neither
    replies nor drops it; the handler must reply and drop it (on_stats, shared/service/durable.py's
    checkpoints)."""


DEFERRED = Deferred()


class Service:
    """Base of the four services; subclasses set `role`, implement `setup`, handlers and `tick`."""

    role = "service"

    def __init__(self, cfg: RunConfig, instance: str, spec: RunSpec):
        self.cfg = cfg
        self.instance = instance
        self.spec = spec
        self.keys = Keys(cfg.run_id)
        self.log = logging.getLogger(f"der.{self.role}.{instance}")
        self.counters: Counter[str] = Counter()
        self.inbox = Inbox(max_bytes=cfg.bus.inbox_max_bytes)
        self.session: zenoh.Session | None = None
        self._declared: list[Any] = []
        self._token: Any = None
        self._ack_pubs: dict[tuple[str, str], Any] = {}
        self._receiver = f"{self.role}/{instance}"  # what its acks name as their receiver
        self.started_at = time.monotonic()
        self.started = False
        # tag -> handler, registered explicitly (subscribe, queryable, handles): grep finds who handles what.
        self._handlers: dict[str, Callable[..., Any]] = {}
        self._batch_handlers: dict[str, Callable[[list[Any]], None]] = {}
        supervisor = os.environ.get(SUPERVISOR_ENV, "")
        self._supervisor = int(supervisor) if supervisor.isdigit() else None
        self._next_supervisor_check = 0.0
        # --until-done: stop cleanly once the learner announces the run's end (containers, several hosts).
        self.until_done = False
        self.run_done: str | None = None  # the learner's reason, once its Done arrived

    # ---- lifecycle ---------------------------------------------------------------------------------
    def open(self) -> None:
        self.session = open_session(self.cfg.bus, self.role, self.cfg.run_id)
        self.setup()
        if self.until_done:
            self.subscribe(self.keys.done, "done", self.on_done)
        self.queryable(self.keys.stats(self.role, self.instance), "stats", self.on_stats)
        self._token = self.session.liveliness().declare_token(self.keys.alive(self.role, self.instance))
        self.started = True  # from here on a failure is a crash (restartable), not a failed start
        self.log.info("started (run %s)", self.cfg.run_id)

    def setup(self) -> None:
        """Declare subscriptions and queryables."""

    def tick(self) -> bool:
        """Periodic work between inbox items; returns True when it did something."""
        return False

    def finish(self) -> None:
        """Last work before the session closes (flush, checkpoint)."""

    def should_stop(self) -> bool:
        """A service may end its own run (the learner, when a stop rule is met)."""
        return False

    # tick() runs at most this often while messages keep coming (the learner, whose tick requests the
    # batches it trains on, sets 0: every pass); an idle service waits IDLE_WAIT_S for a message.
    TICK_EVERY_S = 0.002
    IDLE_WAIT_S = 0.005
    # Messages handled per pass: whatever is queued, up to this many. A run of one tag goes to its batch
    # handler when one is registered (one WAL write, one ack per sender for a burst).
    MAX_BURST = 64

    def run(self, stop: threading.Event) -> None:
        """Serve until `stop` is set; always closes every declaration and the session."""
        try:
            if self.session is None:
                self.open()
            next_tick = 0.0
            while not stop.is_set() and not self.should_stop() and self.run_done is None:
                worked = False
                now = time.monotonic()
                if self._supervisor is not None and now >= self._next_supervisor_check:
                    self._next_supervisor_check = now + SUPERVISOR_CHECK_S
                    if os.getppid() != self._supervisor:
                        self.log.warning("der run (pid %d) is gone; stopping", self._supervisor)
                        break
                if now >= next_tick:
                    worked = self.tick()
                    next_tick = now + self.TICK_EVERY_S
                item = self.next_item(0.0 if worked else self.IDLE_WAIT_S)
                if item is not None:
                    self.handle(self.inbox.drain(item, self.MAX_BURST))
            self.finish()
        finally:
            self.close()

    def next_item(self, timeout: float) -> tuple[str, Any] | None:
        """The next inbox item, waiting up to `timeout` s (a service with another source overrides it)."""
        return self.inbox.get(timeout)

    def handle(self, items: list[tuple[str, Any]]) -> None:
        """Dispatch items in order; consecutive items of a tag with a batch handler go to it together."""
        i, n = 0, len(items)
        while i < n:
            tag = items[i][0]
            batch = self._batch_handlers.get(tag)
            if batch is None:
                self.dispatch(*items[i])
                i += 1
                continue
            j = i + 1
            while j < n and items[j][0] == tag:
                j += 1
            try:
                batch([it[1] for it in items[i:j]])
            except Exception:  # keep serving; a batch handler deals with bad messages one by one itself
                self.counters[f"errors.{tag}"] += 1
                self.log.exception("handler %s_batch failed", tag)
            i = j

    def close(self) -> None:
        if self._token is not None:
            self._token.undeclare()
            self._token = None
        for d in reversed(self._declared):
            try:
                d.undeclare()
            except Exception as e:  # a failed undeclare must not keep the session open
                self.log.debug("undeclare failed: %s", e)
        self._declared.clear()
        for pub in self._ack_pubs.values():
            pub.undeclare()
        self._ack_pubs.clear()
        if self.session is not None:
            self.session.close()
            self.session = None
            self.log.info("stopped")

    def on_done(self, payload: bytes) -> None:
        """The learner ended the run: finish as on a SIGTERM. With access control on, only a learner
        certificate may publish it (shared/security/session.py)."""
        msg = decode_message(payload, (Done,), max_bytes=64 * 1024)
        assert isinstance(msg, Done)
        self.run_done = msg.reason[:200]
        self.log.info("the learner ended the run (%s); stopping", self.run_done)

    # ---- declarations ------------------------------------------------------------------------------
    def handles(self, tag: str, handler: Callable[..., Any],
                batch: Callable[[list[Any]], None] | None = None) -> None:  # fmt: skip
        """Register the handler of inbox items tagged `tag` (and, optionally, the one that takes a run of
        them at once). A subscription's handler takes the payload; a queryable's takes (payload, query)
        and returns its reply; a reply handler's takes the reply."""
        if tag in self._handlers:
            raise ValueError(f"{type(self).__name__}: a handler of {tag!r} is already registered")
        self._handlers[tag] = handler
        if batch is not None:
            self._batch_handlers[tag] = batch

    def subscribe(self, key: str, tag: str, handler: Callable[[bytes], None],
                  batch: Callable[[list[bytes]], None] | None = None) -> None:  # fmt: skip
        self.handles(tag, handler, batch)
        inbox = self.inbox

        def enqueue(sample: Any) -> None:
            data = payload_bytes(sample)
            inbox.put(tag, data, len(data))

        self._declared.append(self.session.declare_subscriber(key, enqueue))

    def queryable(
        self, key: str, tag: str, handler: Callable[[bytes, zenoh.Query], Message | bytes | Deferred | None]
    ) -> None:
        self.handles(tag, handler)
        inbox = self.inbox
        self._declared.append(self.session.declare_queryable(key, lambda q: inbox.put(tag, q)))

    def declare(self, entity: Any) -> Any:
        """Track a publisher or other declaration so close() undeclares it."""
        self._declared.append(entity)
        return entity

    # ---- dispatch ----------------------------------------------------------------------------------
    def dispatch(self, tag: str, item: Any) -> None:
        is_query = isinstance(item, zenoh.Query)
        try:
            handler = self._handlers[tag]
            if is_query:
                reply = handler(payload_bytes(item), item)
                if reply is DEFERRED:
                    is_query = False  # the handler answers it later, and drops it then
                elif reply is not None:
                    self.reply(item, reply)
            else:
                handler(item)
        except WireError as e:
            self.reject(tag, e)
            if is_query:
                self.reply(item, ErrorReply(field=e.field, reason=e.reason))
        except Exception as e:  # keep serving; the traceback goes to the log
            self.counters[f"errors.{tag}"] += 1
            self.log.exception("handler %s failed", tag)
            if is_query:
                self.reply(item, ErrorReply(field=tag, reason=f"internal error: {type(e).__name__}: {e}"))
        finally:
            if is_query:
                item.drop()

    def reject(self, tag: str, err: WireError) -> None:
        self.counters[f"rejected.{tag}"] += 1
        self.counters["rejected"] += 1
        if self.counters["rejected"] <= 20 or self.counters["rejected"] % 1000 == 0:
            self.log.warning("rejected %s message: %s", tag, err)

    def reply(self, query: zenoh.Query, msg: Message | bytes) -> None:
        query.reply(query.key_expr, msg if isinstance(msg, bytes) else msg.encode())

    def reply_message(
        self, reply: Any, expect: type[Message], what: str, keep_empty: bool = False
    ) -> Message | None:
        """The `expect` message of a query reply, or None after counting `<what>_empty` / `<what>_errors`
        (with `keep_empty`, an Empty reply is returned after counting it)."""
        if reply.ok is None:
            self.counters[f"{what}_errors"] += 1
            self.log.debug("%s query failed: %s", what, payload_bytes(reply.err))
            return None
        msg = decode_message(
            payload_bytes(reply.ok), (expect, Empty, ErrorReply), self.spec, self.cfg.bus.max_payload_bytes
        )
        if isinstance(msg, Empty):
            self.counters[f"{what}_empty"] += 1
            return msg if keep_empty else None
        if isinstance(msg, ErrorReply):
            self.counters[f"{what}_errors"] += 1
            self.log.warning("%s refused: %s: %s", what, msg.field, msg.reason)
            return None
        return msg

    def decode(self, payload: bytes, *expect: type[Message]) -> Message:
        return decode_message(payload, expect, self.spec, self.cfg.bus.max_payload_bytes)

    # ---- acknowledgements (shared by the shard and the pool) ---------------------------------------
    MAX_ACK_PUBLISHERS = 1024

    def ack(self, sender: str, incarnation: str, accepted: list[int], rejected: list[tuple[int, str]],
            deferred: list[int] | None = None, retry_after_ms: int = 0) -> None:  # fmt: skip
        """Answer one sender incarnation on its ack key (publishers kept for the most recent ones)."""
        pubs = self._ack_pubs
        pub = pubs.pop((sender, incarnation), None)
        if pub is None:
            if len(pubs) >= self.MAX_ACK_PUBLISHERS:
                pubs.pop(next(iter(pubs))).undeclare()  # least recently used
            pub = blocking_publisher(self.session, self.keys.ack(sender, incarnation))
        pubs[(sender, incarnation)] = pub  # re-insert: dicts keep insertion order, so this marks it recent
        pub.put(encode_ack(
            self._receiver, incarnation, accepted, rejected, deferred or [], retry_after_ms
        ))  # fmt: skip

    def decode_acked(self, payload: bytes, cls: type[Message]) -> Message:
        """Decode an acknowledged message; on failure tell its sender (if readable) so it stops resending."""
        try:
            return self.decode(payload, cls)
        except WireError as e:
            self._tell_rejected(payload, e)
            raise

    def reject_acked(self, tag: str, payload: bytes, err: WireError) -> None:
        """Count an acknowledged message that failed validation and tell its sender (if readable)."""
        self.reject(tag, err)
        self._tell_rejected(payload, err)

    def _tell_rejected(self, payload: bytes, err: WireError) -> None:
        sender, incarnation, seq = peek_sender(payload)
        if sender is not None and incarnation is not None:
            self.ack(sender, incarnation, [], [(seq, str(err))])

    # ---- stats -------------------------------------------------------------------------------------
    def on_stats(self, payload: bytes, query: zenoh.Query) -> Deferred:
        """Answered on the service's own stats key, whatever the query's: a poll of every service at once
        (`der run`'s, der/<run>/*/*/stats) tells each reply's sender by its key."""
        self.decode(payload, StatsRequest)
        stats = Stats(role=self.role, instance=self.instance, data=self.stats())
        query.reply(self.keys.stats(self.role, self.instance), stats.encode())
        query.drop()
        return DEFERRED

    def stats(self) -> dict[str, Any]:
        data: dict[str, Any] = dict(self.counters)
        data["inbox_dropped"] = self.inbox.dropped
        data["inbox"] = self.inbox.stats()
        data["uptime_s"] = round(time.monotonic() - self.started_at, 3)
        data["rss_mib"] = resident_mib()  # this service's process (an actor's workers report their own)
        return data
