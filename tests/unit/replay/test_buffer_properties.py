"""Property-based: the shard's zone / ring bookkeeping against a naive model, under random interleavings
of insert, refresh, sample, priority update, checkpoint and restore (hypothesis stateful testing)."""

from __future__ import annotations

import tempfile
from pathlib import Path

import numpy as np
import pytest
from hypothesis import settings
from hypothesis import strategies as st
from hypothesis.stateful import RuleBasedStateMachine, initialize, invariant, precondition, rule

from services.replay.buffer import EMPTY_UID, ReplayShard
from shared.protocol.transitions import SOURCE_AGENT, SOURCE_HUMAN, SOURCE_POOL, empty_columns
from shared.service.persist import read_checkpoint, write_checkpoint

pytestmark = pytest.mark.unit

OBS, ACT, CAPACITY, ZONE, ALPHA, EPS = 3, 2, 64, 16, 0.5, 1e-6


def _rows(tags: list[float]) -> dict[str, np.ndarray]:
    c = empty_columns(OBS, ACT, len(tags))
    c["reward"][:] = tags
    c["obs"][:] = np.asarray(tags, np.float32)[:, None]
    return c


class NaiveShard:
    """Slot by slot, one row at a time, in plain Python: what the shard should hold."""

    def __init__(self, pinned: int, protect: bool):
        self.tag = [None] * CAPACITY
        self.src = [SOURCE_AGENT] * CAPACITY
        self.uid = [EMPTY_UID] * CAPACITY
        self.prio = [0.0] * CAPACITY
        self.pinned = pinned if protect else 0
        self.zone_ptr = 0 if protect else pinned % ZONE
        self.agent_ptr = 0
        self.next_uid = 0
        self.max_priority = 1.0

    def write(self, slot: int, tag: float, src: int) -> None:
        self.tag[slot], self.src[slot] = tag, src
        self.uid[slot] = self.next_uid
        self.next_uid += 1
        self.prio[slot] = self.max_priority**ALPHA

    def add(self, tags: list[float]) -> None:
        for t in tags:
            self.write(ZONE + self.agent_ptr, t, SOURCE_AGENT)
            self.agent_ptr = (self.agent_ptr + 1) % (CAPACITY - ZONE)

    def refresh(self, tags: list[float]) -> None:
        writable = ZONE - self.pinned
        for t in tags:
            self.write(self.pinned + self.zone_ptr, t, SOURCE_POOL)
            self.zone_ptr = (self.zone_ptr + 1) % writable

    def update(self, idx: np.ndarray, uids: np.ndarray, prios: np.ndarray) -> int:
        applied = 0
        for i, u, p in zip(idx.tolist(), uids.tolist(), prios.tolist(), strict=True):
            if self.uid[i] == u and u != EMPTY_UID:
                self.prio[i] = (p + EPS) ** ALPHA
                self.max_priority = max(self.max_priority, p + EPS)
                applied += 1
        return applied


class ShardMachine(RuleBasedStateMachine):
    @initialize(n_demo=st.integers(0, 6), protect=st.booleans())
    def start(self, n_demo: int, protect: bool) -> None:
        self.tmp = Path(tempfile.mkdtemp())
        self.shard = ReplayShard(capacity=CAPACITY, obs_dim=OBS, act_dim=ACT, demo_capacity=ZONE,
                                 der_enabled=True, alpha=ALPHA, eps=EPS, protect_human_demos=protect,
                                 seed=1)  # fmt: skip
        self.model = NaiveShard(n_demo, protect)
        self.next_tag = 1000.0
        if n_demo:
            tags = self._tags(n_demo)
            self.shard.load_human_demos([_rows(tags)])
            for i, t in enumerate(tags):
                self.model.write(i, t, SOURCE_HUMAN)

    def _tags(self, n: int) -> list[float]:
        tags = [self.next_tag + i for i in range(n)]
        self.next_tag += n
        return tags

    @rule(n=st.integers(1, 30))
    def insert(self, n: int) -> None:
        tags = self._tags(n)
        self.shard.add(_rows(tags))
        self.model.add(tags)

    @rule(n=st.integers(1, 8))
    def refresh(self, n: int) -> None:
        n = min(n, ZONE - self.model.pinned)
        tags = self._tags(n)
        self.shard.add_demo_episode(_rows(tags))
        self.model.refresh(tags)

    @precondition(lambda self: self.shard.size > 0)
    @rule(batch=st.integers(1, 40), seed=st.integers(0, 2**16), stale=st.booleans())
    def sample_and_update(self, batch: int, seed: int, stale: bool) -> None:
        s = self.shard.sample(batch)
        idx = s["indices"]
        assert all(self.model.uid[i] != EMPTY_UID for i in idx.tolist()), "sampled an empty slot"
        assert [self.model.tag[i] for i in idx.tolist()] == s["reward"].tolist()
        assert (s["weights"] <= 1.0 + 1e-6).all()
        if stale:  # rows rewritten between the sample and its update must keep their new priority
            self.insert(5)
        prios = np.random.default_rng(seed).random(batch) * 3
        assert self.shard.update_priorities(idx, s["uids"], prios) == self.model.update(idx, s["uids"], prios)

    @rule()
    def checkpoint_and_restore(self) -> None:
        meta, arrays = self.shard.state_dict()
        path = self.tmp / "shard.ckpt"
        write_checkpoint(path, meta, arrays)
        meta2, arrays2 = read_checkpoint(path)
        restored = ReplayShard(capacity=CAPACITY, obs_dim=OBS, act_dim=ACT, demo_capacity=ZONE,
                               der_enabled=True, alpha=ALPHA, eps=EPS,
                               protect_human_demos=self.shard.protect_human_demos, seed=99)  # fmt: skip
        restored.load_state_dict(meta2, arrays2)
        if self.shard.size:
            a, b = self.shard.sample(16), restored.sample(16)  # the sampling RNG is restored too
            np.testing.assert_array_equal(a["indices"], b["indices"])
        self.shard = restored

    @invariant()
    def slots_match_the_model(self) -> None:
        m, s = self.model, self.shard
        np.testing.assert_array_equal(s.uid, m.uid)
        np.testing.assert_array_equal(s.source, m.src)
        live = [i for i in range(CAPACITY) if m.uid[i] != EMPTY_UID]
        assert s.size == len(live)
        np.testing.assert_array_equal(s._data["reward"][live], [m.tag[i] for i in live])
        assert s.priority_sum() == pytest.approx(sum(m.prio), rel=1e-9)
        assert s.max_priority == pytest.approx(m.max_priority)
        zone = s.stats()["zone_by_source"]
        assert zone["human_demo"] == sum(m.src[i] == SOURCE_HUMAN for i in live if i < ZONE)
        assert zone["pool_demo"] == sum(m.src[i] == SOURCE_POOL for i in live if i < ZONE)


ShardMachine.TestCase.settings = settings(max_examples=30, stateful_step_count=25)
test_shard_bookkeeping = ShardMachine.TestCase
