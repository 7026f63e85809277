"""What comes from the network besides subscriber payloads: liveliness keys, stats and weights replies,
and the ranges of transition values. Each bad form is refused with the field named (issue 8, part 1)."""

from __future__ import annotations

import numpy as np
import pytest

from services.learner.cluster_stats import MAX_COUNT, ClusterStats
from shared.config import load_config
from shared.protocol.fast_codecs import decode_fragment, decode_sample_reply
from shared.protocol.keys import Keys, shard_index
from shared.protocol.messages import (
    EpisodeMetrics,
    EpisodeRecord,
    ExperienceFragment,
    RunSpec,
    SampleBatch,
    Stats,
    Weights,
    decode_message,
)
from shared.protocol.transitions import pack_columns, random_columns
from shared.protocol.wire import WireError
from tests.support.factories import episode_record

pytestmark = pytest.mark.unit
SPEC = RunSpec(obs_dim=13, act_dim=6, max_fragment_rows=200, max_sample_batch=1024, max_episode_steps=500)
KEYS = Keys("r1")


# ---- liveliness keys -------------------------------------------------------------------------------
@pytest.mark.parametrize(
    ("key", "expected"),
    [
        ("der/r1/alive/replay/0", ("replay", "0")),
        ("der/r1/alive/worker/actor-0.w3", ("worker", "actor-0.w3")),
        ("der/r1/alive/learner/0", ("learner", "0")),
        ("der/r2/alive/replay/0", None),  # another run
        ("der/r1/alive/replay", None),
        ("der/r1/alive/replay/0/extra", None),
        ("der/r1/alive/evilrole/0", None),
        ("der/r1/alive/replay/" + "x" * 65, None),
        ("der/r1/alive/replay/a b", None),
        ("der/r1/alive/replay/", None),
    ],
)
def test_only_the_liveliness_keys_der_declares_are_parsed(key: str, expected) -> None:
    assert KEYS.parse_alive(key) == expected


@pytest.mark.parametrize(
    ("instance", "expected"),
    [("0", 0), ("1", 1), ("2", None), ("evil", None), ("01", None), ("+1", None), ("-1", None),
     ("1.0", None), ("\u00b2", None), ("", None), ("9" * 30, None)],
)  # fmt: skip
def test_a_shard_instance_is_one_of_the_runs_indices_as_der_writes_it(instance: str, expected) -> None:
    assert shard_index(instance, 2) == expected


# ---- stats replies (the learner's view of the shards and the pool) ----------------------------------
def _cluster() -> ClusterStats:
    cfg = load_config(None, ["run_id=r1", "replay.num_shards=2"])
    return ClusterStats(cfg, Keys(cfg.run_id))


def _shard_data(**over) -> dict:
    shard = {"size": 120, "capacity": 1000, "agent_size": 100, "zone_size": 20,
             "zone_by_source": {"human_demo": 15, "pool_demo": 5, "agent": 0},
             "inserted": {"agent": 100, "human_demo": 15, "pool_demo": 5}, "max_priority": 1.5,
             "sampled_by_source": {"agent": 900, "human_demo": 70, "pool_demo": 30},
             "something_new": [1, 2]}  # fmt: skip
    shard.update(over)
    return {"shard": shard, "inserts_deferred": 0, "samples_refused": 3, "uptime_s": 1.0}


def _stats(role: str, instance: str, data: dict) -> bytes:
    return Stats(role=role, instance=instance, data=data).encode()


def test_good_stats_replies_are_kept_as_the_fields_the_learner_reads() -> None:
    c = _cluster()
    c.accept(KEYS.stats("replay", "1"), _stats("replay", "1", _shard_data()))
    c.accept(KEYS.stats("pool", "0"), _stats("pool", "0", {"episodes": 4, "transitions": 90, "x": "y"}))
    assert c.replay_size() == 120
    assert c.shards[1]["shard"]["zone_by_source"] == {"human_demo": 15, "pool_demo": 5, "agent": 0}
    assert c.shards[1]["samples_refused"] == 3 and "something_new" not in c.shards[1]["shard"]
    assert c.shards[1]["shard"]["sampled_by_source"] == {"agent": 900, "human_demo": 70, "pool_demo": 30}
    assert c.pool["episodes"] == 4 and "x" not in c.pool


@pytest.mark.parametrize(
    ("key_instance", "role", "instance", "data", "field"),
    [
        ("0", "replay", "0", {"shard": "not a dict"}, "stats.data.shard"),
        ("0", "replay", "0", {"shard": {"size": -1}}, "stats.data.shard.size"),
        ("0", "replay", "0", {"shard": {"size": "12"}}, "stats.data.shard.size"),
        ("0", "replay", "0", {"shard": {"size": 1.5}}, "stats.data.shard.size"),
        ("0", "replay", "0", {"shard": {"size": True}}, "stats.data.shard.size"),
        ("0", "replay", "0", {"shard": {"size": MAX_COUNT + 1}}, "stats.data.shard.size"),
        ("0", "replay", "0", {"shard": {}}, "stats.data.shard.size"),
        (
            "0",
            "replay",
            "0",
            _shard_data(zone_by_source={"human_demo": -3}),
            "stats.data.shard.zone_by_source",
        ),
        (
            "0",
            "replay",
            "0",
            _shard_data(sampled_by_source={"pool_demo": "many"}),
            "stats.data.shard.sampled_by_source",
        ),
        ("0", "replay", "0", {**_shard_data(), "rate": {"inserted": 5}}, "stats.data.rate.min_size"),
        ("0", "replay", "0", {**_shard_data(), "samples_refused": -2}, "stats.data.samples_refused"),
        ("evil", "replay", "evil", _shard_data(), "stats.instance"),
        ("2", "replay", "2", _shard_data(), "stats.instance"),  # past the run's 2 shards
        ("1", "pool", "1", {"episodes": 1}, "stats.instance"),
        ("0", "actor", "0", {}, "stats.role"),
        ("1", "replay", "0", _shard_data(), "stats"),  # says shard 0, came on shard 1's key
        ("0", "pool", "0", {"episodes": 2**60}, "stats.data.episodes"),
    ],
)
def test_bad_stats_replies_are_refused_naming_the_field_and_keep_the_last_good(
    key_instance: str, role: str, instance: str, data: dict, field: str
) -> None:
    c = _cluster()
    c.accept(KEYS.stats("replay", "0"), _stats("replay", "0", _shard_data()))
    c.accept(KEYS.stats("pool", "0"), _stats("pool", "0", {"episodes": 4}))
    before = (dict(c.shards), dict(c.pool))
    key_role = "pool" if role == "pool" else "replay"
    with pytest.raises(WireError) as e:
        c.accept(KEYS.stats(key_role, key_instance), _stats(role, instance, data))
    assert e.value.field.startswith(field), e.value
    assert (c.shards, c.pool) == before and c.replay_size() == 120


@pytest.mark.parametrize(
    ("payload", "field"),
    [(b"\x93garbage", "payload"), (Weights.__name__.encode(), "payload"), (b"", "payload")],
)
def test_a_stats_reply_that_is_not_stats_is_refused(payload: bytes, field: str) -> None:
    with pytest.raises(WireError) as e:
        _cluster().accept(KEYS.stats("replay", "0"), payload)
    assert e.value.field == field


def test_a_reply_of_another_kind_is_refused() -> None:
    with pytest.raises(WireError, match="envelope.k"):
        _cluster().accept(KEYS.stats("pool", "0"), _weights())


# ---- transition ranges -----------------------------------------------------------------------------
def _changed(seed: int, change: dict) -> dict:
    cols = random_columns(np.random.default_rng(seed), 13, 6, 8)
    for (name, row), value in change.items():
        cols[name][row] = value
    return cols


BAD_VALUES = [
    ({("action", 2): 1.5}, "action"),
    ({("action", 7): -1.0001}, "action"),
    ({("done", 0): 0.5}, "done"),
    ({("done", 3): -1.0}, "done"),
    ({("discount", 1): 1.01}, "discount"),
    ({("discount", 6): -0.5}, "discount"),
    # Finite, not plausible (issue 36): such a reward took the top priority in a shard.
    ({("obs", 2): 2e6}, "obs"),
    ({("reward", 4): -3e38}, "reward"),
    ({("next_obs", 0): 1.5e6}, "next_obs"),
]


def _fragment(cols: dict) -> bytes:
    return ExperienceFragment(
        sender="a.w0", incarnation="0123456789abcdef", seq=1, worker=0, policy_version=0, columns=cols
    ).encode()


@pytest.mark.parametrize(("change", "column"), BAD_VALUES)
@pytest.mark.parametrize("packed", [False, True])
def test_a_fragment_with_a_value_out_of_range_is_refused(change: dict, column: str, packed: bool) -> None:
    cols = _changed(1, change)
    payload = _fragment(dict(pack_columns(cols)) if packed else cols)
    with pytest.raises(WireError, match=f"columns.{column}"):
        decode_message(payload, (ExperienceFragment,), SPEC)
    with pytest.raises(WireError, match=f"columns.{column}"):
        decode_fragment(payload, SPEC)


def test_the_edges_of_every_range_are_accepted() -> None:
    cols = random_columns(np.random.default_rng(2), 13, 6, 4)
    cols["action"][0] = [-1.0, 1.0, -1.0, 1.0, 0.0, -0.0]
    cols["done"][:] = [0.0, 1.0, -0.0, 1.0]
    cols["discount"][:] = [0.0, 1.0, 0.5, 1.0]
    decode_fragment(_fragment(cols), SPEC)


@pytest.mark.parametrize(("change", "column"), BAD_VALUES)
def test_a_sample_batch_with_a_value_out_of_range_is_refused(change: dict, column: str) -> None:
    cols = _changed(3, change)
    n = 8
    batch = SampleBatch(
        shard_id=0, indices=np.arange(n, dtype=np.int64), uids=np.arange(n, dtype=np.int64),
        weights=np.ones(n, np.float32), source=np.zeros(n, np.uint8), columns=cols,
    ).encode()  # fmt: skip
    with pytest.raises(WireError, match=f"columns.{column}"):
        decode_sample_reply(batch, SPEC)


def test_an_episode_with_implausible_observations_or_rewards_is_refused() -> None:
    obs = np.zeros((6, 13), np.float32)
    obs[3, 1] = 5e6
    with pytest.raises(WireError, match=r"episode.obs: values beyond the plausible \+-1e\+06"):
        decode_message(episode_record(steps=5, obs=obs), (EpisodeRecord,), SPEC)
    reward = np.full(5, -1.0, np.float32)
    reward[0] = 3e38
    with pytest.raises(WireError, match="episode.reward"):
        decode_message(episode_record(steps=5, reward=reward), (EpisodeRecord,), SPEC)


def test_an_episode_with_an_action_out_of_range_is_refused() -> None:
    decode_message(episode_record(steps=5), (EpisodeRecord,), SPEC)
    action = np.zeros((5, 6), np.float32)
    action[4, 2] = 3.0
    with pytest.raises(WireError, match="episode.action"):
        decode_message(episode_record(steps=5, action=action), (EpisodeRecord,), SPEC)


def _metrics(**over) -> bytes:
    fields = dict(
        actor_id="a", worker=0, episode_id=1, episode_return=-3.0, length=50, success=False, policy_version=2,
        obs_count=51, obs_mean=np.zeros(13), obs_m2=np.ones(13),
    )  # fmt: skip
    fields.update(over)
    return EpisodeMetrics(**fields).encode()


@pytest.mark.parametrize(
    ("over", "field"),
    [({"length": 501}, "episode_metrics.length"), ({"obs_count": 52}, "episode_metrics.obs_count"),
     ({"obs_m2": -np.ones(13)}, "episode_metrics.obs_m2"), ({"worker": -1}, "episode_metrics.worker"),
     ({"policy_version": -2}, "episode_metrics.policy_version"),
     ({"obs_mean": np.full(13, 1e300)}, "episode_metrics.obs_mean"),
     ({"episode_return": 1e300}, "episode_metrics.episode_return")],
)  # fmt: skip
def test_episode_metrics_out_of_range_are_refused(over: dict, field: str) -> None:
    decode_message(_metrics(), (EpisodeMetrics,), SPEC)
    with pytest.raises(WireError, match=field):
        decode_message(_metrics(**over), (EpisodeMetrics,), SPEC)


# ---- weights replies -------------------------------------------------------------------------------
def _weights(**over) -> bytes:
    fields = dict(
        incarnation="00000000000000c1", version=7, arrays={"l0.weight": np.zeros((4, 13), np.float32)},
        obs_count=10,
        obs_mean=np.zeros(13), obs_m2=np.ones(13), obs_clip=5.0,
    )  # fmt: skip
    fields.update(over)
    return Weights(**fields).encode()


@pytest.mark.parametrize(
    ("over", "field"),
    [({"version": 2**62}, "weights.version"), ({"version": -1}, "weights.version"),
     ({"obs_mean": np.zeros(12)}, "weights.obs_mean"), ({"obs_m2": -np.ones(13)}, "weights.obs_m2"),
     ({"obs_mean": np.full(13, np.nan)}, "weights.obs_mean"),
     ({"arrays": {"l0.weight": np.full((4, 13), np.inf, np.float32)}}, "weights.arrays.l0.weight"),
     ({"arrays": {"l0.weight": np.zeros((4, 13), np.int32)}}, "weights.arrays.l0.weight")],
)  # fmt: skip
def test_bad_weights_are_refused_naming_the_field(over: dict, field: str) -> None:
    decode_message(_weights(), (Weights,), SPEC)
    with pytest.raises(WireError, match=field):
        decode_message(_weights(**over), (Weights,), SPEC)


# ---- Done: der run stops only on its learner's -----------------------------------------------------
def test_der_run_takes_only_the_done_its_learner_wrote_a_summary_for(tmp_path) -> None:
    import json
    import os
    import time

    from der.run.train import genuine_done
    from shared.protocol.messages import Done

    cfg = load_config(None, ["run_id=r1", f"out_dir={tmp_path}"])
    started = time.time()
    real = Done(reason="success_rate 0.95 >= 0.9", run_dir=str(cfg.run_dir))
    assert not genuine_done(cfg, real, started)  # no summary yet: nobody finished
    cfg.run_dir.mkdir(parents=True)
    summary = cfg.run_dir / "summary.json"
    summary.write_text(json.dumps({"reason": real.reason}))
    assert genuine_done(cfg, real, started)
    assert not genuine_done(cfg, Done(reason="time budget", run_dir=str(cfg.run_dir)), started)
    assert not genuine_done(cfg, Done(reason=real.reason, run_dir=str(tmp_path / "elsewhere")), started)
    os.utime(summary, (started - 3600, started - 3600))  # the summary of an earlier life (a resumed run)
    assert not genuine_done(cfg, real, started)
    summary.write_text("{not json")
    assert not genuine_done(cfg, real, started)


@pytest.mark.parametrize(
    ("key", "receiver"),
    [("der/r1/replay/0/insert", "replay/0"), ("der/r1/replay/12/insert", "replay/12"),
     ("der/r1/pool/episodes", "pool/0"), ("der/r1/replay/01/insert", None), ("der/r2/replay/0/insert", None),
     ("der/r1/replay/0/sample", None), ("elsewhere", None)],
)  # fmt: skip
def test_the_receiver_an_insert_key_is_acked_by(key: str, receiver) -> None:
    assert KEYS.receiver_of(key) == receiver
