"""The learner's TensorBoard scalars (services/learner/tensorboard_log.py): which progress.csv cells and
shard stats become which tags, and that the event files read back with TensorBoard's own reader."""

from __future__ import annotations

import math

import pytest

from services.learner.tensorboard_log import ScalarLog, scalars

pytestmark = pytest.mark.unit

ROW = {"iteration": 2, "env_steps": 1500, "success_rate": 0.25, "episode_reward_mean": "", "alpha": "",
       "critic_loss": float("nan"), "mean_q": -3.5, "shard0_size": 900, "shard1_zone_pool": 40,
       "updates_per_s": 120.0}  # fmt: skip
SHARD0 = {"inserted": {"agent": 800, "human_demo": 100, "pool_demo": 0},
          "zone_by_source": {"agent": 0, "human_demo": 100, "pool_demo": 0}, "refreshes": 3}  # fmt: skip
SHARDS = {0: {"shard": SHARD0}}


def test_numeric_cells_and_shard_stats_become_tags() -> None:
    got = scalars(ROW, SHARDS)
    want = {"progress/iteration": 2.0, "progress/env_steps": 1500.0, "progress/success_rate": 0.25,
            "progress/mean_q": -3.5, "progress/updates_per_s": 120.0, "shard0/size": 900.0,
            "shard1/zone_pool": 40.0, "shard0/inserted_agent": 800.0, "shard0/inserted_human_demo": 100.0,
            "shard0/inserted_pool_demo": 0.0, "shard0/zone_agent": 0.0, "shard0/zone_human_demo": 100.0,
            "shard0/zone_pool_demo": 0.0, "shard0/refreshes": 3.0}  # fmt: skip
    assert got == want  # empty cells ("") and NaN losses are left out


def test_event_files_read_back_at_each_iterations_env_steps(tmp_path) -> None:
    from tensorboard.backend.event_processing.event_accumulator import EventAccumulator

    log = ScalarLog(tmp_path / "tb")
    log.write(ROW, SHARDS)
    log.write({**ROW, "iteration": 3, "env_steps": 3000, "success_rate": 0.5}, {})
    log.close()
    acc = EventAccumulator(str(tmp_path / "tb"))
    acc.Reload()
    events = acc.Scalars("progress/success_rate")
    assert [(e.step, e.value) for e in events] == [(1500, 0.25), (3000, 0.5)]
    assert [e.step for e in acc.Scalars("shard0/inserted_agent")] == [1500]
    assert "progress/critic_loss" not in acc.Tags()["scalars"]
    assert math.isclose(acc.Scalars("progress/mean_q")[-1].value, -3.5)


def test_mean_q_is_drawn_in_the_band_the_rewards_allow(tmp_path) -> None:
    from tensorboard.backend.event_processing.event_accumulator import EventAccumulator
    from tensorboard.plugins.custom_scalar import metadata

    got = scalars({**ROW, "q_bound": 15.5}, {})
    assert got["progress/q_bound"] == 15.5 and got["progress/q_bound_low"] == -15.5
    assert "progress/q_bound_low" not in scalars({**ROW, "q_bound": ""}, {})
    log = ScalarLog(tmp_path / "tb")
    log.write({**ROW, "q_bound": 15.5}, {})
    log.close()
    acc = EventAccumulator(str(tmp_path / "tb"))
    acc.Reload()
    assert acc.Scalars("progress/q_bound")[-1].value == 15.5
    (tag,) = acc.PluginTagToContent(metadata.PLUGIN_NAME)  # the critic chart's layout
    layout = acc.Tensors(tag)[0].tensor_proto.string_val[0]
    assert b"progress/mean_q" in layout and b"progress/q_bound_low" in layout


def test_off_writes_nothing(tmp_path) -> None:
    log = ScalarLog(tmp_path / "tb", enabled=False)
    log.write(ROW, SHARDS)
    log.close()
    assert not (tmp_path / "tb").exists()
