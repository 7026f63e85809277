"""The DER refresh of one shard (services/replay/der.py): when it asks the pool, what an admitted episode
becomes in the zone (the n-step rows a naive loop gives, tagged as pool rows), and what a refused one
leaves (nothing)."""

from __future__ import annotations

import numpy as np
import pytest

from services.replay.buffer import ReplayShard
from services.replay.der import DemoRefresh
from shared.config import load_config
from shared.protocol.messages import EpisodeRecord, decode_message
from shared.protocol.transitions import SOURCE_POOL
from shared.protocol.wire import WireError
from tests.support.factories import episode_record

pytestmark = pytest.mark.unit

OBS, ACT, STEPS = 3, 2, 12


def setup(interval: int = 100, n_step: int = 3, gamma: float = 0.9) -> tuple[DemoRefresh, ReplayShard]:
    cfg = load_config(
        None, [f"der.refresh_interval={interval}", f"actor.n_step={n_step}", f"actor.gamma={gamma}"]
    )
    shard = ReplayShard(capacity=400, obs_dim=OBS, act_dim=ACT, demo_capacity=50, der_enabled=True, seed=0)
    return DemoRefresh(cfg, shard, start_s=0.0), shard


def episode(**over) -> EpisodeRecord:
    rng = np.random.default_rng(5)
    payload = episode_record(STEPS, OBS, ACT, reward=rng.standard_normal(STEPS).astype(np.float32), **over)
    return decode_message(payload, (EpisodeRecord,))


def add_agent_rows(shard: ReplayShard, n: int) -> None:
    cols = {
        "obs": np.zeros((n, OBS), np.float32), "action": np.zeros((n, ACT), np.float32),
        "reward": np.zeros(n, np.float32), "next_obs": np.zeros((n, OBS), np.float32),
        "done": np.zeros(n, np.float32), "discount": np.full(n, 0.9, np.float32),
    }  # fmt: skip
    shard.add(cols)


def test_one_request_at_a_time_every_interval_and_a_quick_retry_after_nothing():
    refresh, shard = setup(interval=100)
    assert not refresh.start_if_due(0.0)  # nothing inserted yet
    add_agent_rows(shard, 99)
    assert not refresh.start_if_due(1.0)
    add_agent_rows(shard, 1)
    assert refresh.start_if_due(2.0) and refresh.in_flight
    add_agent_rows(shard, 10)
    assert not refresh.start_if_due(3.0)  # one in flight: never a second
    refresh.finish(4.0)  # the pool had nothing
    assert not refresh.start_if_due(4.0 + 0.5 * DemoRefresh.RETRY_S)
    assert refresh.start_if_due(4.0 + DemoRefresh.RETRY_S)  # asked again soon, not an interval later
    refresh.admit(episode())
    refresh.finish(6.0)
    assert not refresh.start_if_due(6.0 + DemoRefresh.RETRY_S)  # it brought one: back to the interval
    add_agent_rows(shard, 100)
    assert refresh.start_if_due(7.0)  # 100 rows since the last request


def test_an_admitted_episode_enters_the_zone_as_the_naive_n_step_rows():
    n, gamma = 3, 0.9
    refresh, shard = setup(n_step=n, gamma=gamma)
    msg = episode()
    refresh.admit(msg)
    st = shard.stats()
    assert st["zone_by_source"]["pool_demo"] == STEPS and shard.refreshes == 1 and refresh.got == 1
    zone = shard.state_dict()[1]
    r = msg.reward.astype(np.float64)
    # A naive n-step return per step t: sum of gamma^k r[t+k] over what is left of the episode.
    want = [sum(gamma**k * r[t + k] for k in range(min(n, STEPS - t))) for t in range(STEPS)]
    got_rewards = np.sort(zone["col.reward"][zone["source"] == SOURCE_POOL])
    np.testing.assert_allclose(got_rewards, np.sort(np.array(want, np.float32)), rtol=1e-5, atol=1e-6)


def test_a_refused_episode_leaves_the_zone_as_it_was():
    refresh, shard = setup()
    refresh.required_provenance = "mtls-acl:actor"  # what a run with TLS and access control requires
    before = shard.stats()
    with pytest.raises(WireError) as e:
        refresh.admit(episode(provenance=""))
    assert e.value.field == "episode.provenance"
    assert shard.stats()["zone_by_source"] == before["zone_by_source"] and refresh.got == 0
    refresh.admit(episode(provenance="mtls-acl:actor"))
    assert shard.stats()["zone_by_source"]["pool_demo"] == STEPS
