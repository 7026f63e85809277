"""The learner's view of the shards and the pool: it polls their stats queryables and keeps, of each
reply, only the fields it reads (replay size, zones, insert and rate counts), parsed strictly.

Stats replies come from the network, so anyone who can reach it may send one. A reply is taken only
when it says it is from one of this run's shards (an index in 0..replay.num_shards-1) or from the pool,
came on that service's own stats key, and every field the learner reads is a non-negative int of at
most MAX_COUNT (or a finite float); else it is refused with a WireError naming the field, which the
service's dispatch counts in `rejected.stats_reply`. What an earlier good reply said is kept.
"""

from __future__ import annotations

from typing import Annotated, Any

import zenoh
from pydantic import BaseModel, ConfigDict, Field, ValidationError

from shared.bus.inbox import reply_handler
from shared.bus.session import payload_bytes
from shared.config import RunConfig
from shared.protocol.keys import Keys, shard_index
from shared.protocol.messages import Stats, StatsRequest, decode_message
from shared.protocol.wire import WireError

MAX_COUNT = 2**53  # larger counts are refused: no shard holds or inserts that many transitions
Count = Annotated[int, Field(strict=True, ge=0, le=MAX_COUNT)]


class _View(BaseModel):
    # Fields the learner does not read are ignored (a newer shard may report more); no coercion.
    model_config = ConfigDict(extra="ignore", frozen=True, strict=True)


class PerSourceView(_View):
    """A count per transition source (shared.protocol.transitions.SOURCE_NAMES)."""

    agent: Count = 0
    human_demo: Count = 0
    pool_demo: Count = 0


class ShardView(_View):
    size: Count
    capacity: Count = 0
    agent_size: Count = 0
    agent_capacity: Count = 0
    zone_size: Count = 0
    zone_capacity: Count = 0
    zone_pinned: Count = 0
    zone_by_source: PerSourceView = PerSourceView()
    inserted: PerSourceView = PerSourceView()
    inserted_total: Count = 0
    refreshes: Count = 0
    sampled_by_source: PerSourceView = PerSourceView()
    max_priority: Annotated[float, Field(ge=0.0, allow_inf_nan=False)] = 0.0


class RateView(_View):
    inserted: Count
    min_size: Count
    sampled: Count


class ShardStatsView(_View):
    shard: ShardView
    rate: RateView | None = None
    inserts_deferred: Count = 0
    samples_refused: Count = 0


class PoolStatsView(_View):
    episodes: Count = 0
    transitions: Count = 0
    bytes: Count = 0
    added: Count = 0
    evicted: Count = 0
    sampled: Count = 0


def _parse(view: type[_View], data: dict[str, Any], what: str) -> dict[str, Any]:
    try:
        return view.model_validate(data).model_dump(exclude_none=True)
    except ValidationError as e:
        err = e.errors()[0]
        loc = ".".join(str(x) for x in err["loc"])
        raise WireError(f"stats.data.{loc}" if loc else "stats.data", f"{what}: {err['msg']}") from None


class ClusterStats:
    """The newest good stats of each shard (by index) and of the pool, as plain dicts."""

    def __init__(self, cfg: RunConfig, keys: Keys):
        self.cfg, self.keys = cfg, keys
        self.shards: dict[int, dict[str, Any]] = {}
        self.pool: dict[str, Any] = {}

    def poll(self, session: zenoh.Session, inbox: Any, live_shards: list[str]) -> None:
        """Ask every live shard and the pool; the replies come to the inbox as `stats_reply` items."""
        req = StatsRequest().encode()
        # Every reply, not one per key: a peer answering on a shard's key must not hide the shard's own.
        every_reply = zenoh.QueryConsolidation(zenoh.ConsolidationMode.NONE)
        for key in [self.keys.stats("replay", s) for s in live_shards] + [self.keys.stats("pool", "0")]:
            session.get(key, handler=reply_handler(inbox, "stats_reply"), payload=req, timeout=2.0,
                        target=zenoh.QueryTarget.ALL, consolidation=every_reply)  # fmt: skip

    def take(self, reply: Any) -> bool:
        """Keep what a query reply says; False for a failed query. Raises WireError for a reply refused."""
        if reply.ok is None:
            return False
        self.accept(str(reply.ok.key_expr), payload_bytes(reply.ok))
        return True

    def accept(self, key: str, payload: bytes) -> None:
        """Keep what a Stats payload that came on `key` says, or raise the WireError naming the field."""
        msg = decode_message(payload, (Stats,), None, self.cfg.bus.max_payload_bytes)
        if msg.role == "replay":
            k = shard_index(msg.instance, self.cfg.replay.num_shards)
            if k is None:
                raise WireError("stats.instance", f"{msg.instance[:40]!r} is not a shard of this run "
                                f"(0..{self.cfg.replay.num_shards - 1})")  # fmt: skip
        elif msg.role == "pool":
            if msg.instance != "0":
                raise WireError("stats.instance", f"{msg.instance[:40]!r}: the run's pool is 0")
        else:
            raise WireError("stats.role", f"{msg.role[:40]!r}: the learner asks only shards and the pool")
        if key != self.keys.stats(msg.role, msg.instance):
            raise WireError("stats", f"a reply for {msg.role}/{msg.instance[:40]} came on {key[:120]!r}")
        if msg.role == "replay":
            self.shards[k] = _parse(ShardStatsView, msg.data, f"shard {k}")
        else:
            self.pool = _parse(PoolStatsView, msg.data, "pool")

    def replay_size(self) -> int:
        """Transitions the shards hold, demos in their zones included."""
        return sum(s["shard"]["size"] for s in self.shards.values())

    def agent_inserted(self) -> int:
        """Agent transitions (one per env step) the shards have taken in, demos not counted."""
        return sum(s["shard"]["inserted"]["agent"] for s in self.shards.values())
