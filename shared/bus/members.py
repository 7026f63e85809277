"""Who has been a member of the run: ids ever seen holding a liveliness token of one role (issue 8, part 4).

`KnownMembers` is fed liveliness samples (PUT on join, DELETE on loss) and remembers every instance it
saw join during this process's life, so a worker that has just exited still counts for the messages it
sent before it left. `Probation` gives an id not (yet) known a short grace, because a token and the
first message after it travel separately: a receiver defers (the pool) or holds (the learner) such a
message for a while and refuses it only once the grace is over. Both are pure; `watch_members`
declares the liveliness subscriber that feeds a KnownMembers (as shared.bus.liveness.LiveSet does its own).

Tokens are untrusted input: a key that is not one der declares (`Keys.parse_alive`), of another role,
or whose instance `accept` refuses is counted in `rejected` and never becomes a member. With security
off anyone can declare a worker token: membership stops a peer that does not, not one that does.
"""

from __future__ import annotations

import re
import threading
from collections import OrderedDict
from collections.abc import Callable
from typing import Any

from shared.protocol.keys import MAX_INSTANCE_LEN

_INSTANCE = re.compile(rf"[A-Za-z0-9_.\-]{{1,{MAX_INSTANCE_LEN}}}")


def plausible_instance(instance: Any) -> bool:
    """`instance` could be a liveliness token's instance (Keys.parse_alive): others are never members."""
    return type(instance) is str and _INSTANCE.fullmatch(instance) is not None


class KnownMembers:
    """Instances of one role ever seen holding a liveliness token (thread-safe: fed on Zenoh's thread).

    At most `max_members` are remembered; a join beyond that evicts the oldest member no longer live
    (live ones are never evicted), or is refused and counted in `overflow` when all are live.
    """

    def __init__(
        self, keys: Any, role: str, max_members: int = 100_000, accept: Callable[[str], bool] | None = None
    ):
        self._keys = keys
        self.role = role
        self._accept = accept
        self.max_members = max_members
        self._ever: OrderedDict[str, None] = OrderedDict()  # oldest join first
        self._live: set[str] = set()
        self._lock = threading.Lock()
        self.rejected = 0  # liveliness events of refused keys
        self.overflow = 0  # joins refused because every remembered member was live
        self.evicted = 0  # members forgotten to make room

    def on_sample(self, key: str, put: bool) -> None:
        """One liveliness event: `put` True when the token was declared, False when it went away."""
        parsed = self._keys.parse_alive(key)
        accept = self._accept
        if parsed is None or parsed[0] != self.role or (accept is not None and not accept(parsed[1])):
            with self._lock:
                self.rejected += 1
            return
        if put:
            self.add(parsed[1])
        else:
            with self._lock:
                self._live.discard(parsed[1])

    def add(self, instance: str) -> bool:
        """Record `instance` as live (and so ever seen); False when there was no room for it."""
        with self._lock:
            if instance in self._ever:
                self._live.add(instance)
                return True
            if len(self._ever) >= self.max_members and not self._evict_one():
                self.overflow += 1
                return False
            self._ever[instance] = None
            self._live.add(instance)
            return True

    def _evict_one(self) -> bool:
        for old in self._ever:  # oldest first; under the lock
            if old not in self._live:
                del self._ever[old]
                self.evicted += 1
                return True
        return False

    def __contains__(self, instance: object) -> bool:
        with self._lock:
            return instance in self._ever

    def live(self) -> list[str]:
        with self._lock:
            return sorted(self._live)

    def __len__(self) -> int:
        with self._lock:
            return len(self._ever)

    def stats(self) -> dict[str, int]:
        with self._lock:
            return {
                "known": len(self._ever), "live": len(self._live), "rejected": self.rejected,
                "overflow": self.overflow, "evicted": self.evicted,
            }  # fmt: skip


class Probation:
    """The grace an id not known as a member gets: `grace_s` from the first time it was asked about.

    `waiting(id, now)` is True while that grace lasts (`left` says how long), False once it is over
    (the id is then refused until it becomes a member). At most `max_ids` ids are tracked, the oldest
    forgotten first (a forgotten id gets a new grace: a peer cycling through names gets its messages
    deferred, never stored). Not thread-safe: used on a service's own thread.
    """

    def __init__(self, grace_s: float, max_ids: int = 10_000):
        self.grace_s = grace_s
        self.max_ids = max_ids
        self._first: OrderedDict[str, float] = OrderedDict()

    def left(self, member_id: str, now: float) -> float:
        """Seconds of `member_id`'s grace left (> 0 while it lasts, 0 once over); the first ask starts it."""
        first = self._first.get(member_id)
        if first is None:
            if len(self._first) >= self.max_ids:
                self._first.popitem(last=False)
            self._first[member_id] = first = now
        return max(0.0, self.grace_s - (now - first))

    def waiting(self, member_id: str, now: float) -> bool:
        return self.left(member_id, now) > 0.0

    def forget(self, member_id: str) -> None:
        """It became a member: its entry is no longer needed."""
        self._first.pop(member_id, None)

    def __len__(self) -> int:
        return len(self._first)


def watch_members(session: Any, keys: Any, members: KnownMembers) -> Any:
    """Declare the liveliness subscriber (with history: the tokens declared before it too) that feeds
    `members` with the tokens of its role; returns it (undeclare it on close)."""
    import zenoh

    put = zenoh.SampleKind.PUT

    def on_change(sample: Any) -> None:
        members.on_sample(str(sample.key_expr), sample.kind == put)

    return session.liveliness().declare_subscriber(keys.alive_role(members.role), on_change, history=True)


__all__ = ["KnownMembers", "Probation", "plausible_instance", "watch_members"]
