"""ReplayShard: priorities, IS weights, FIFO rings, the DER demo zone, stale updates, bad inputs."""

from __future__ import annotations

import numpy as np
import pytest

from services.replay.buffer import ReplayShard
from services.replay.der import RefreshSchedule
from shared.protocol.transitions import COLUMNS, SOURCE_AGENT, SOURCE_HUMAN, SOURCE_POOL, empty_columns

pytestmark = pytest.mark.unit

OBS, ACT = 3, 2


def _cols(n: int, tag: float = 0.0) -> dict[str, np.ndarray]:
    """n rows whose reward column is tag + row index, so every stored row is identifiable."""
    c = empty_columns(OBS, ACT, n)
    c["reward"][:] = tag + np.arange(n, dtype=np.float32)
    c["obs"][:] = c["reward"][:, None]
    return c


def _shard(**kw) -> ReplayShard:
    args = dict(capacity=100, obs_dim=OBS, act_dim=ACT, demo_capacity=10, der_enabled=True, seed=0)
    args.update(kw)
    return ReplayShard(**args)


def _rewards(shard: ReplayShard, lo: int, hi: int) -> np.ndarray:
    return shard._data["reward"][lo:hi]


# ------------------------------------------------------------------------------------ priorities / IS
def test_sample_keys_dtypes_and_shapes() -> None:
    shard = _shard()
    shard.add(_cols(20))
    batch = shard.sample(8)
    assert set(batch) == {*COLUMNS, "indices", "uids", "weights", "source", "probabilities"}
    assert batch["indices"].dtype == np.int64 and batch["uids"].dtype == np.int64
    assert batch["weights"].dtype == np.float32 and batch["source"].dtype == np.uint8
    assert batch["obs"].shape == (8, OBS) and batch["action"].shape == (8, ACT)
    assert all(batch[k].dtype == np.float32 for k in COLUMNS)
    np.testing.assert_array_equal(batch["reward"], shard._data["reward"][batch["indices"]])


def test_is_weights_match_naive_formula() -> None:
    alpha, beta, eps = 0.6, 0.4, 1e-6
    shard = _shard(alpha=alpha, beta=beta, eps=eps, der_enabled=False, demo_capacity=0)
    shard.add(_cols(30))
    rng = np.random.default_rng(3)
    batch = shard.sample(30)
    prio = rng.random(30) * 5
    assert shard.update_priorities(batch["indices"], batch["uids"], prio) == 30
    # Naive reference: priority of every slot from its last update (last duplicate wins).
    p = np.full(100, np.nan)
    for i, v in zip(batch["indices"], prio, strict=True):
        p[i] = v + eps
    p[:30] = np.where(np.isnan(p[:30]), 1.0, p[:30])  # never-updated rows keep the initial max priority 1
    leaf = p[:30] ** alpha
    probs = leaf / leaf.sum()
    n = 30
    w_all = (n * probs) ** -beta
    out = shard.sample(64)
    i = out["indices"]
    np.testing.assert_allclose(out["probabilities"], probs[i], rtol=1e-10)
    np.testing.assert_allclose(out["weights"], w_all[i] / w_all.max(), rtol=1e-6)
    assert (out["weights"] <= 1.0).all()


def test_new_transitions_get_max_priority() -> None:
    shard = _shard(alpha=0.5)
    shard.add(_cols(10))
    b = shard.sample(10)
    shard.update_priorities(b["indices"], b["uids"], np.full(10, 8.0))
    assert shard.max_priority == pytest.approx(8.0 + 1e-6)
    shard.add(_cols(5, tag=100))
    new_slots = np.flatnonzero(shard._data["reward"] >= 100)
    np.testing.assert_allclose(shard._tree.values(new_slots), (8.0 + 1e-6) ** 0.5)
    # max_priority is the max ever seen: lowering priorities does not lower it.
    b = shard.sample(10)
    shard.update_priorities(b["indices"], b["uids"], np.full(10, 0.1))
    assert shard.max_priority == pytest.approx(8.0 + 1e-6)


def test_stratified_sampling_frequencies_follow_priorities() -> None:
    shard = _shard(der_enabled=False, demo_capacity=0, alpha=1.0)
    shard.add(_cols(4))
    slots = np.arange(4)
    shard.update_priorities(slots, shard.uid[slots], np.array([1.0, 2.0, 3.0, 4.0]))
    counts = np.zeros(100)
    for _ in range(500):
        counts += np.bincount(shard.sample(64)["indices"], minlength=100)
    freq = counts[:4] / counts.sum()
    np.testing.assert_allclose(freq, np.array([1, 2, 3, 4]) / 10, atol=0.01)


# ---------------------------------------------------------------------------------------- agent ring
def test_agent_ring_fifo_overwrites_oldest() -> None:
    shard = _shard(capacity=20, demo_capacity=5)
    shard.load_human_demos([_cols(3, tag=-100)])
    assert shard.agent_capacity == 15
    shard.add(_cols(10, tag=0))
    shard.add(_cols(10, tag=1000))  # 5 of these wrap around onto the 5 oldest agent rows
    ring = _rewards(shard, 5, 20)
    np.testing.assert_array_equal(np.sort(ring), np.sort(np.r_[np.arange(5, 10), 1000 + np.arange(10)]))
    assert shard.size == 3 + 15
    # A batch bigger than the ring keeps its newest rows only.
    shard.add(_cols(40, tag=5000))
    np.testing.assert_array_equal(np.sort(_rewards(shard, 5, 20)), 5000 + np.arange(25, 40))
    np.testing.assert_array_equal(_rewards(shard, 0, 3), -100 + np.arange(3))  # zone untouched
    assert shard.stats()["inserted"]["agent"] == 60


def test_uids_are_monotonic_and_empty_is_minus_one() -> None:
    shard = _shard(capacity=10, demo_capacity=2)
    assert (shard.uid == -1).all()
    shard.add(_cols(4))
    shard.add(_cols(4))
    assert shard.uid[2:10].tolist() == list(range(8))
    shard.add(_cols(2))
    assert shard.uid[2:4].tolist() == [8, 9]


# ------------------------------------------------------------------------------------------- DER zone
def test_der_refresh_evicts_human_demos_first_by_default() -> None:
    shard = _shard(demo_capacity=10)
    shard.load_human_demos([_cols(4, tag=-10), _cols(3, tag=-20)])
    st = shard.stats()
    assert st["zone_by_source"] == {"agent": 0, "human_demo": 7, "pool_demo": 0}
    shard.add_demo_episode(_cols(5, tag=100))  # 3 free + 2 oldest human rows evicted
    src = shard.source[:10]
    assert np.count_nonzero(src == SOURCE_HUMAN) == 5 and np.count_nonzero(src == SOURCE_POOL) == 5
    assert set(_rewards(shard, 0, 10)[src == SOURCE_HUMAN]) == {-8.0, -7.0, -20.0, -19.0, -18.0}
    shard.add_demo_episode(_cols(5, tag=200))  # evicts the remaining 5 human rows (the oldest)
    assert shard.stats()["zone_by_source"] == {"agent": 0, "human_demo": 0, "pool_demo": 10}
    shard.add_demo_episode(_cols(4, tag=300))  # now the oldest pool rows (episode 100) go
    zone = set(_rewards(shard, 0, 10).tolist())
    assert zone == {104.0, *range(200, 205), *range(300, 304)}
    assert shard.stats()["refreshes"] == 3


def test_der_protected_human_demos_are_pinned() -> None:
    shard = _shard(demo_capacity=10, protect_human_demos=True)
    shard.load_human_demos([_cols(3, tag=-10)])
    for k in range(20):
        shard.add_demo_episode(_cols(1 + k % 7, tag=100 * (k + 1)))
    np.testing.assert_array_equal(_rewards(shard, 0, 3), -10 + np.arange(3))
    assert (shard.source[:3] == SOURCE_HUMAN).all()
    st = shard.stats()
    assert st["zone_pinned"] == 3 and st["zone_by_source"]["human_demo"] == 3
    assert st["zone_by_source"]["pool_demo"] == 7
    with pytest.raises(ValueError, match=r"8 transitions.*7 writable"):
        shard.add_demo_episode(_cols(8))


def test_protected_demos_must_leave_room_for_an_episode() -> None:
    shard = _shard(demo_capacity=10, protect_human_demos=True)
    with pytest.raises(ValueError, match="room for one more episode"):
        shard.load_human_demos([_cols(4), _cols(4)])


def test_der_demos_bigger_than_demo_capacity_grow_the_zone_and_all_stay() -> None:
    """Issue 10, fix 1: the zone holds every human demo plus room for a pool episode; none is dropped."""
    shard = _shard(demo_capacity=10, episode_room=6)
    shard.load_human_demos([_cols(4, tag=-10), _cols(5, tag=-20), _cols(5, tag=-30)])
    st = shard.stats()
    assert st["zone_capacity"] == 14 + 6 and st["agent_capacity"] == 100 - 20
    assert st["zone_by_source"]["human_demo"] == 14
    assert set(_rewards(shard, 0, 14).tolist()) == {*range(-10, -6), *range(-20, -15), *range(-30, -25)}
    shard.add_demo_episode(_cols(6, tag=100))  # the room after the demos: no human row evicted yet
    assert shard.stats()["zone_by_source"] == {"agent": 0, "human_demo": 14, "pool_demo": 6}


@pytest.mark.parametrize("der", [True, False])
def test_demos_that_cannot_fit_are_refused_and_the_shard_is_unchanged(der: bool) -> None:
    shard = _shard(capacity=50, demo_capacity=5, der_enabled=der, episode_room=5)
    with pytest.raises(
        ValueError, match=r"needs 26 slots \(human demos 21 \+ room for a pool episode 5.*25 of 50"
    ):
        shard.load_human_demos([_cols(10), _cols(11)])
    assert shard.size == 0 and shard.stats()["zone_by_source"]["human_demo"] == 0
    shard.load_human_demos([_cols(10), _cols(10)])  # 20 + 5 fits
    assert shard.stats()["zone_by_source"]["human_demo"] == 20


@pytest.mark.parametrize("demos", [[], [7], [7, 9, 3]])
def test_der_on_and_off_get_the_same_agent_ring(demos: list[int]) -> None:
    """Issue 10, fix 4: the same agent capacity in both arms, with or without human demos."""
    on, off = (_shard(demo_capacity=10, episode_room=8, der_enabled=d) for d in (True, False))
    for shard in (on, off):
        if demos:
            shard.load_human_demos([_cols(n) for n in demos])
    reserved = max(10, sum(demos) + 8)
    assert on.agent_capacity == off.agent_capacity == 100 - reserved
    assert on.stats()["zone_capacity"] == reserved and off.stats()["zone_capacity"] == sum(demos)
    for shard in (on, off):  # the agent ring starts after the reserved slots and never reaches the zone
        shard.add(_cols(250, tag=1000))
        assert (shard.source[reserved:] == SOURCE_AGENT).all() and shard.stats()[
            "agent_size"
        ] == 100 - reserved
        assert (shard.uid[sum(demos) : reserved] == -1).all()  # no pool episode yet: the rest is empty


def test_pool_episodes_enter_at_max_priority() -> None:
    shard = _shard(demo_capacity=10)
    shard.load_human_demos([_cols(10, tag=-10)])
    shard.add(_cols(20))
    b = shard.sample(30)
    shard.update_priorities(b["indices"], b["uids"], np.linspace(0.0, 0.01, 30))
    shard.update_priorities(b["indices"][:1], b["uids"][:1], np.array([50.0]))
    shard.update_priorities(b["indices"][:1], b["uids"][:1], np.array([0.0]))  # max stays 50
    shard.add_demo_episode(_cols(4, tag=100))
    pool = np.flatnonzero(shard.source == SOURCE_POOL)
    assert pool.size == 4
    np.testing.assert_allclose(shard._tree.values(pool), (50.0 + 1e-6) ** 0.5)


def test_add_demo_episode_source_and_der_off() -> None:
    shard = _shard()
    shard.add_demo_episode(_cols(2), source=SOURCE_HUMAN)
    assert shard.stats()["zone_by_source"]["human_demo"] == 2
    with pytest.raises(ValueError, match="source"):
        shard.add_demo_episode(_cols(2), source=7)
    off = _shard(der_enabled=False, demo_capacity=0)
    with pytest.raises(ValueError, match="der_enabled"):
        off.add_demo_episode(_cols(2))


def test_der_off_demos_permanent_after_many_adds() -> None:
    shard = _shard(capacity=50, der_enabled=False, demo_capacity=0)
    shard.load_human_demos([_cols(6, tag=-10), _cols(4, tag=-20)])
    st = shard.stats()
    assert st["zone_capacity"] == 10 and st["agent_capacity"] == 40
    for k in range(100):
        shard.add(_cols(7, tag=1000 * k))
    expected = np.r_[-10 + np.arange(6), -20 + np.arange(4)]
    np.testing.assert_array_equal(_rewards(shard, 0, 10), expected)
    assert (shard.source[:10] == SOURCE_HUMAN).all() and (shard.source[10:] == SOURCE_AGENT).all()
    st = shard.stats()
    assert st["size"] == 50 and st["zone_size"] == 10 and st["agent_size"] == 40
    assert st["zone_by_source"] == {"agent": 0, "human_demo": 10, "pool_demo": 0}
    assert st["inserted_total"] == 710
    with pytest.raises(ValueError, match=r"more than half the shard \(25 of 50\)"):
        _shard(capacity=50, der_enabled=False, demo_capacity=0).load_human_demos([_cols(26)])


def test_protect_flag_is_a_no_op_without_der() -> None:
    shard = _shard(capacity=50, der_enabled=False, demo_capacity=0, protect_human_demos=True)
    shard.load_human_demos([_cols(5, tag=-10)])
    shard.add(_cols(200))
    np.testing.assert_array_equal(_rewards(shard, 0, 5), -10 + np.arange(5))
    assert shard.stats()["zone_pinned"] == 0 and shard.agent_capacity == 45


def test_load_human_demos_only_before_adds() -> None:
    shard = _shard()
    shard.add(_cols(2))
    with pytest.raises(ValueError, match="before any other data"):
        shard.load_human_demos([_cols(2)])
    shard = _shard()
    shard.load_human_demos([])
    with pytest.raises(ValueError, match="once"):
        shard.load_human_demos([_cols(2)])


# ------------------------------------------------------------------------------------ stale updates
def test_stale_priority_updates_are_ignored() -> None:
    shard = _shard(capacity=12, demo_capacity=2, alpha=1.0)
    shard.add(_cols(10))
    b = shard.sample(10)
    shard.add(_cols(5, tag=100))  # overwrites the 5 oldest agent rows
    overwritten = np.isin(b["indices"], np.arange(2, 7))
    before = shard._tree.values(b["indices"])
    applied = shard.update_priorities(b["indices"], b["uids"], np.full(10, 3.0))
    assert applied == int(np.count_nonzero(~overwritten))
    after = shard._tree.values(b["indices"])
    np.testing.assert_array_equal(after[overwritten], before[overwritten])
    np.testing.assert_allclose(after[~overwritten], 3.0 + 1e-6)
    # A uid for an empty slot never applies.
    empty = _shard()
    assert empty.update_priorities(np.array([50]), np.array([-1]), np.array([1.0])) == 0


def test_bad_priority_updates_raise_and_apply_nothing() -> None:
    shard = _shard()
    shard.add(_cols(10))
    b = shard.sample(4)
    before = shard._tree.values(np.arange(100)).copy()
    for bad in (np.nan, np.inf, -1.0):
        prio = np.array([1.0, 2.0, bad, 3.0])
        with pytest.raises(ValueError, match="priorities"):
            shard.update_priorities(b["indices"], b["uids"], prio)
    with pytest.raises(ValueError, match="4 indices, 3 uids"):
        shard.update_priorities(b["indices"], b["uids"][:3], np.ones(4))
    with pytest.raises(ValueError, match="indices must lie"):
        shard.update_priorities(np.array([100]), np.array([0]), np.ones(1))
    np.testing.assert_array_equal(shard._tree.values(np.arange(100)), before)
    assert shard.max_priority == 1.0


@pytest.mark.parametrize("alpha", [0.5, 1.0, 0.7])  # sqrt, identity and pow in the compiled update
def test_priority_update_last_duplicate_wins_among_live_rows(alpha: float) -> None:
    eps = 1e-6
    shard = _shard(capacity=12, demo_capacity=2, alpha=alpha, eps=eps)
    shard.add(_cols(10))
    slots = np.array([3, 5, 3, 7, 5, 3])
    uids = shard.uid[slots].copy()
    shard.add(_cols(1, tag=100))  # overwrites slot 2 only: all of slots stay live
    uids[3] = -1  # an empty-slot uid never applies
    prio = np.array([1.0, 2.0, 3.0, 4.0, 5.0, 6.0], dtype=np.float32)
    assert shard.update_priorities(slots, uids, prio) == 5
    np.testing.assert_allclose(
        shard._tree.values(np.array([3, 5, 7])), [(6 + eps) ** alpha, (5 + eps) ** alpha, 1.0]
    )
    assert shard.max_priority == pytest.approx(6.0 + eps)


def test_sample_is_the_stratified_search_of_the_tree() -> None:
    shard = _shard(alpha=1.0)
    shard.add(_cols(60))
    b = shard.sample(60)
    shard.update_priorities(b["indices"], b["uids"], np.random.default_rng(1).random(60) * 3)
    out = shard.sample(32, rng=np.random.default_rng(5))
    tree = shard._tree
    prefix = (np.arange(32) + np.random.default_rng(5).random(32)) * tree.total() / 32
    idx = tree.find_prefixsum(prefix)
    np.testing.assert_array_equal(out["indices"], idx)
    assert (np.diff(idx) >= 0).all()  # one draw per segment, in order
    for k in COLUMNS:
        np.testing.assert_array_equal(out[k], shard._data[k][idx])
    # The same draw as packed rows: one contiguous block that every column is a view of.
    packed, extra = shard.sample_packed(32, rng=np.random.default_rng(5))
    assert packed.block.flags.c_contiguous and packed.block.shape == (32, 2 * 3 + 2 + 3)
    np.testing.assert_array_equal(extra["indices"], idx)
    for k in COLUMNS:
        np.testing.assert_array_equal(packed[k], out[k])
        assert np.shares_memory(packed[k], packed.block)
    np.testing.assert_array_equal(out["uids"], shard.uid[idx])
    np.testing.assert_array_equal(out["source"], shard.source[idx])


def test_insert_across_the_ring_end_gets_consecutive_uids_and_max_priority() -> None:
    shard = _shard(capacity=20, demo_capacity=5)
    shard.add(_cols(12))
    b = shard.sample(12)
    shard.update_priorities(b["indices"], b["uids"], np.full(12, 3.0))
    shard.add(_cols(6, tag=100))  # 3 slots before the ring end (17..19), 3 after it (5..7)
    wrapped = np.r_[17:20, 5:8]
    np.testing.assert_array_equal(shard._data["reward"][wrapped], 100 + np.arange(6))
    np.testing.assert_array_equal(shard.uid[wrapped], 12 + np.arange(6))
    np.testing.assert_allclose(shard._tree.values(wrapped), (3.0 + 1e-6) ** 0.5)
    assert shard.size == 15 and shard._tree.total() == pytest.approx(15 * (3.0 + 1e-6) ** 0.5)


# --------------------------------------------------------------------------------------- bad inputs
@pytest.mark.parametrize(
    ("kw", "match"),
    [
        ({"capacity": 1}, "capacity must be"),
        ({"capacity": 10.5}, "capacity must be an integer"),
        ({"obs_dim": 0}, "obs_dim"),
        ({"demo_capacity": 0}, r"demo_capacity must be in \[1, 50\], got 0"),
        ({"demo_capacity": 51}, "got 51"),
        ({"der_enabled": False, "demo_capacity": -1}, r"demo_capacity must be in \[0, 50\], got -1"),
        ({"der_enabled": False, "demo_capacity": 51}, "got 51"),
        ({"episode_room": 51}, r"episode_room must be in \[0, 50\], got 51"),
        ({"alpha": -0.1}, "alpha"),
        ({"beta": 1.5}, "beta"),
        ({"eps": 0.0}, "eps"),
    ],
)
def test_constructor_validates(kw: dict, match: str) -> None:
    with pytest.raises(ValueError, match=match):
        _shard(**kw)


def test_bad_columns_and_sample_args_raise() -> None:
    shard = _shard()
    with pytest.raises(ValueError, match="empty"):
        shard.sample(4)
    cols = _cols(3)
    del cols["done"]
    with pytest.raises(ValueError, match="missing columns"):
        shard.add(cols)
    cols = _cols(3)
    cols["obs"] = np.zeros((3, OBS + 1), np.float32)
    with pytest.raises(ValueError, match=r"'obs' has shape \(3, 4\), expected \(3, 3\)"):
        shard.add(cols)
    cols = _cols(3)
    cols["reward"][1] = np.nan
    with pytest.raises(ValueError, match="NaN"):
        shard.add(cols)
    assert shard.size == 0
    shard.add(_cols(3))
    with pytest.raises(ValueError, match="batch_size"):
        shard.sample(0)
    with pytest.raises(ValueError, match=r"11 transitions.*10 writable"):
        shard.add_demo_episode(_cols(11))


def test_sample_with_explicit_rng_is_reproducible() -> None:
    shard = _shard()
    shard.add(_cols(50))
    a = shard.sample(16, rng=np.random.default_rng(7))
    b = shard.sample(16, rng=np.random.default_rng(7))
    np.testing.assert_array_equal(a["indices"], b["indices"])


# ---------------------------------------------------------------------------------- refresh schedule
def test_refresh_schedule_by_transitions_and_time() -> None:
    by_count = RefreshSchedule(interval_transitions=100)
    assert not by_count.due(99, 1e9)
    assert by_count.due(100, 0.0)
    by_count.mark(100, 0.0)
    assert not by_count.due(150, 0.0) and by_count.due(200, 0.0)

    by_time = RefreshSchedule(interval_s=10.0, start_s=5.0)
    assert not by_time.due(10**9, 14.9) and by_time.due(0, 15.0)
    by_time.mark(0, 15.0)
    assert not by_time.due(0, 20.0)

    both = RefreshSchedule(interval_transitions=1000, interval_s=60.0)
    assert both.due(1000, 1.0) and both.due(1, 60.0) and not both.due(999, 59.0)
    for bad in ({}, {"interval_transitions": 0}, {"interval_s": -1.0}, {"interval_s": float("nan")}):
        with pytest.raises(ValueError):
            RefreshSchedule(**bad)


def test_refresh_schedule_retries_soon_after_an_empty_attempt() -> None:
    s = RefreshSchedule(interval_transitions=1000)
    s.mark(1000, 10.0)  # an attempt at 1000 inserted that found the pool empty
    assert not s.due(1001, 10.5)
    s.retry(10.0, 1.0)
    assert not s.due(1001, 10.9) and s.due(1001, 11.0)  # due again 1 s later, far before 2000
    s.mark(1001, 11.0)  # the retry brought an episode: back to the normal interval
    assert not s.due(1500, 100.0) and s.due(2001, 100.0)
    with pytest.raises(ValueError):
        s.retry(0.0, 0.0)


@pytest.mark.parametrize(("sizes", "capacity"), [([5, 7, 3], 100), ([30, 40, 25], 100), ([60, 80], 100)])
def test_add_rows_of_a_burst_stores_what_one_add_each_stores(sizes: list[int], capacity: int) -> None:
    """A shard's burst (add_rows: one write) and the same fragments added one by one: the same rows
    in the same slots, the same sources, sizes and counts, and the same priorities; across the ring's
    end and for a burst larger than the ring (90 slots here) alike."""
    from shared.protocol.transitions import pack_columns

    one, burst = _shard(capacity=capacity), _shard(capacity=capacity)
    frags = [_cols(n, tag=1000.0 * (i + 1)) for i, n in enumerate(sizes)]
    one.add(_cols(50, tag=-1000.0))
    burst.add(_cols(50, tag=-1000.0))  # the ring's write pointer is past its start
    for f in frags:
        one.add(f)
    burst.add_rows([pack_columns(f).block for f in frags])
    np.testing.assert_array_equal(burst._rows, one._rows)
    np.testing.assert_array_equal(burst.source, one.source)
    np.testing.assert_array_equal(burst.uid >= 0, one.uid >= 0)
    assert burst.size == one.size and burst.inserted == one.inserted
    np.testing.assert_allclose(burst._tree.values(np.arange(capacity)), one._tree.values(np.arange(capacity)))
    live = burst.uid[burst.uid >= 0]
    assert len(np.unique(live)) == live.size  # uids stay unique
    burst.add_rows([])
    assert burst.size == one.size


# ------------------------------------------------------------------------ demo priority (issue 10, 7)
def _zone_and_ring(mode: str) -> ReplayShard:
    """A DER shard with 4 human-demo rows and a 3-row pool episode in the zone, and 10 agent rows."""
    shard = _shard(demo_capacity=10, alpha=0.5, eps=1e-6, demo_priority=mode, demo_bonus=0.25)
    shard.load_human_demos([_cols(4, tag=-10)])
    shard.add_demo_episode(_cols(3, tag=100))
    shard.add(_cols(10, tag=1000))
    return shard


def _naive_leaves(mode: str, sources: np.ndarray, td: np.ndarray, max_before: float) -> np.ndarray:
    """The leaves (p + eps) ** alpha a slow reference computes for one update of every row."""
    demo = sources != SOURCE_AGENT
    p = td.astype(np.float64).copy()
    if mode == "bonus":
        p[demo] += 0.25
    elif mode == "top":
        p[demo] = max(max_before, td[~demo].max())
    return (p + 1e-6) ** 0.5


@pytest.mark.parametrize("mode", ["td", "top", "bonus"])
def test_demo_priority_modes_against_a_naive_reference(mode: str) -> None:
    shard = _zone_and_ring(mode)
    slots = np.r_[np.arange(7), 10 + np.arange(10)]  # the zone's 7 rows and the ring's 10
    assert (shard.source[:4] == SOURCE_HUMAN).all() and (shard.source[4:7] == SOURCE_POOL).all()
    rng = np.random.default_rng(3)
    for _ in range(3):  # repeated updates: `top` follows the shard's max as it grows
        td = rng.uniform(0.0, 3.0, slots.size)
        max_before = shard.max_priority
        assert shard.update_priorities(slots, shard.uid[slots], td) == slots.size
        want = _naive_leaves(mode, shard.source[slots], td, max_before)
        np.testing.assert_allclose(shard._tree.values(slots), want, rtol=1e-12)
    if mode == "top":  # every demo row is at the shard's top priority (max_priority holds p + eps)
        np.testing.assert_allclose(shard._tree.values(np.arange(7)), shard.max_priority**0.5, rtol=1e-6)
        assert shard._tree.values(np.arange(7)).min() >= shard._tree.values(slots).max()


@pytest.mark.parametrize("mode", ["top", "bonus"])
def test_a_bad_update_is_refused_whole_in_every_demo_mode(mode: str) -> None:
    shard = _zone_and_ring(mode)
    slots = np.arange(7)
    before = shard._tree.values(np.arange(20)).copy()
    for prio, match in (([np.nan] + [1.0] * 6, "NaN"), ([-1.0] + [1.0] * 6, ">= 0")):
        with pytest.raises(ValueError, match=match):
            shard.update_priorities(slots, shard.uid[slots], np.asarray(prio))
    with pytest.raises(ValueError, match=r"indices must lie in \[0, 100\)"):
        shard.update_priorities(np.array([0, 100]), np.array([0, 0]), np.array([1.0, 1.0]))
    np.testing.assert_array_equal(shard._tree.values(np.arange(20)), before)


def test_demo_priority_settings_are_checked() -> None:
    with pytest.raises(ValueError, match="demo_priority must be one of td, top, bonus"):
        _shard(demo_priority="max")
    with pytest.raises(ValueError, match="demo_bonus"):
        _shard(demo_bonus=-1.0)


def test_sampled_by_source_counts_every_transition_handed_out_and_survives_a_checkpoint() -> None:
    shard = _shard(demo_capacity=10)
    shard.load_human_demos([_cols(6, tag=-10)])
    shard.add(_cols(30))
    shard.add_demo_episode(_cols(4, tag=100))
    naive = {"agent": 0, "human_demo": 0, "pool_demo": 0}
    names = {SOURCE_AGENT: "agent", SOURCE_HUMAN: "human_demo", SOURCE_POOL: "pool_demo"}
    for batch in (16, 1, 40):
        for s in shard.sample(batch)["source"]:
            naive[names[int(s)]] += 1
    assert shard.sampled_by_source() == naive and sum(naive.values()) == 57
    assert shard.stats()["sampled_by_source"] == naive
    assert naive["human_demo"] > 0 and naive["pool_demo"] > 0  # max priority: drawn with the agent rows
    meta, arrays = shard.state_dict()
    again = _shard(demo_capacity=10)
    again.load_state_dict(meta, arrays)
    assert again.sampled_by_source() == naive
    older = {k: v for k, v in meta.items() if k != "sampled"}  # a state of a build before the counts
    fresh = _shard(demo_capacity=10)
    fresh.load_state_dict(older, arrays)
    assert fresh.sampled_by_source() == {"agent": 0, "human_demo": 0, "pool_demo": 0}
    with pytest.raises(ValueError, match="sampled counts"):
        _shard(demo_capacity=10).load_state_dict({**meta, "sampled": {"agent": -1}}, arrays)
