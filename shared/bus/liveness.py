"""Who is alive now: `LiveSet` follows one role's liveliness tokens (PUT on join, DELETE on loss), for
the actors' choice of shard and the learner's. Who has ever been a member is shared/bus/members.py.
"""

from __future__ import annotations

import threading
from collections.abc import Callable
from typing import Any

import zenoh

from shared.protocol.keys import shard_index


class LiveSet:
    """Instances of one role that hold a liveliness token now (PUT on join, DELETE on loss).

    Liveliness keys are untrusted input: a key that is not one der declares (Keys.parse_alive), or whose
    instance `accept` refuses (for shards: an index outside the run's configured ones), is counted in
    `rejected` and never becomes a member, so callers can use members as they are.
    """

    def __init__(
        self, session: zenoh.Session, keys: Any, role: str, accept: Callable[[str], bool] | None = None
    ):
        self._keys = keys
        self._role = role
        self._accept = accept
        self._members: set[str] = set()
        self._lock = threading.Lock()
        self.rejected = 0  # liveliness events (PUT or DELETE) of refused keys
        self._sub = session.liveliness().declare_subscriber(
            keys.alive_role(role), self._on_change, history=True
        )

    @classmethod
    def shards(cls, session: zenoh.Session, keys: Any, num_shards: int) -> LiveSet:
        """The run's live replay shards: members are "0".."num_shards-1" only."""
        return cls(session, keys, "replay", accept=lambda inst: shard_index(inst, num_shards) is not None)

    def _on_change(self, sample: Any) -> None:
        parsed = self._keys.parse_alive(str(sample.key_expr))
        if (
            parsed is None
            or parsed[0] != self._role
            or (self._accept is not None and not self._accept(parsed[1]))
        ):
            with self._lock:
                self.rejected += 1
            return
        with self._lock:
            if sample.kind == zenoh.SampleKind.PUT:
                self._members.add(parsed[1])
            else:
                self._members.discard(parsed[1])

    def members(self) -> list[str]:
        with self._lock:
            return sorted(self._members)

    def close(self) -> None:
        self._sub.undeclare()

    undeclare = close
