"""The learner's iteration log: progress.csv rows from counters and shard stats, and the stop rules."""

from __future__ import annotations

import csv

import pytest

from der.run.train import success_line
from services.learner.progress import EPISODE_COLUMNS, EpisodeLog, IterationLog, progress_columns
from shared.config import ConfigError, load_config

pytestmark = pytest.mark.unit


def _state(**kw) -> dict:
    base = {"time_s": 10.0, "dt": 10.0, "env_steps": 1000, "episodes": 10, "updates": 500, "samples": 128000,
            "updates0": 0, "samples0": 0, "metrics": {"critic_loss": 0.5}, "weights_version": 3}  # fmt: skip
    return {**base, **kw}


def test_rows_follow_the_columns_and_the_window(tmp_path) -> None:
    cfg = load_config(None, ["stop.min_episodes=2", "replay.num_shards=2"])
    log = IterationLog(cfg, tmp_path / "progress.csv")
    log.open()
    for ret, ok in ((1.0, True), (3.0, False), (2.0, True), (0.0, True)):
        log.add_episode(ret, 50, ok)
    shards = {0: {"shard": {"size": 7, "zone_by_source": {"human_demo": 2, "pool_demo": 1, "agent": 0}}}}
    row = log.close(_state(), shards, {"episodes": 4, "transitions": 200})
    assert row["success_rate"] == 0.75 and row["episode_reward_mean"] == 1.5
    assert row["updates_per_s"] == 50.0 and row["samples_per_s"] == 12800.0
    assert row["shard0_size"] == 7 and row["shard1_size"] == 0 and row["zone_human_total"] == 2
    assert log.best_success == 0.75 and log.window == []
    log.close(_state(time_s=20.0), shards, {})  # an empty iteration does not count: final and best kept
    log.close_file()
    rows = list(csv.DictReader((tmp_path / "progress.csv").open()))
    assert [r["iteration"] for r in rows] == ["1", "2"]
    assert list(rows[0]) == progress_columns(2)
    assert log.best_success == 0.75 and log.last_success == 0.75 and log.counted == 1


def test_final_and_best_success_count_only_iterations_of_min_episodes(tmp_path) -> None:
    """Long episodes (Pendulum: 200 steps) leave most iterations short of stop.min_episodes. The final
    and the best success rate both come from the iterations that count, so final never beats best and
    a run whose iterations never counted says so (issue 36, class 11: main printed 'final 0.742, best
    0.000' for such a run)."""
    cfg = load_config(None, ["stop.min_episodes=10"])
    log = IterationLog(cfg, tmp_path / "progress.csv")
    log.open()

    def iteration(wins: int, n: int) -> None:
        for i in range(n):
            log.add_episode(0.0, 200, i < wins)
        log.close(_state(), {}, {})

    iteration(3, 4)
    assert (log.last_success, log.best_success, log.counted) == (0.0, 0.0, 0)
    iteration(6, 10)
    iteration(2, 2)  # 1.0 over 2 episodes: does not count
    iteration(3, 10)
    assert (log.last_success, log.best_success, log.counted) == (0.3, 0.6, 2)
    log.close_file()
    summary = {
        "final_success_rate": 0.3,
        "best_success_rate": 0.6,
        "success_iterations": 2,
        "min_episodes": 10,
    }
    assert (
        success_line(summary) == "  success rate (the 2 iterations of 10+ episodes): final 0.300, best 0.600"
    )
    none = {**summary, "success_iterations": 0, "final_success_rate": 0.0, "best_success_rate": 0.0}
    assert "not measured (no iteration had stop.min_episodes=10 episodes)" in success_line(none)


@pytest.mark.parametrize(
    ("sets", "episodes", "elapsed", "expect"),
    [
        (["stop.success_rate=0.5", "stop.min_episodes=2"], [True, True], 1.0, "success_rate 1.000 >= 0.5"),
        (["stop.success_rate=0.5", "stop.min_episodes=3"], [True, True], 1.0, None),  # too few episodes
        (["stop.success_rate=null", "stop.iterations=1"], [], 1.0, "reached 1 iterations"),
        (["stop.success_rate=null", "stop.time_s=5"], [], 6.0, "time budget 5 s spent"),
        (["stop.success_rate=null", "stop.time_s=5"], [], 4.0, None),
        (["stop.success_rate=null", "stop.env_steps=1000"], [], 1.0, "env step budget 1000 reached"),
        (["stop.success_rate=null", "stop.env_steps=1001"], [], 1.0, None),  # _state has 1000
    ],
)
def test_stop_rules(tmp_path, sets, episodes, elapsed, expect) -> None:
    log = IterationLog(load_config(None, sets), tmp_path / "p.csv")
    for ok in episodes:
        log.add_episode(0.0, 10, ok)
    row = log.close(_state(), {}, {})
    assert log.stop_reason(row, elapsed) == expect


def test_the_success_rule_can_pool_a_window_of_iterations_episode_weighted(tmp_path) -> None:
    sets = ["stop.success_rate=0.8", "stop.min_episodes=4", "stop.success_window=3"]
    log = IterationLog(load_config(None, sets), tmp_path / "p.csv")
    reasons = []
    # iterations of (successes, episodes): one lucky iteration alone does not stop the run
    for wins, n in ((0, 4), (4, 4), (0, 0), (3, 4), (8, 8), (10, 10)):
        for i in range(n):
            log.add_episode(0.0, 10, i < wins)
        reasons.append(log.stop_reason(log.close(_state(), {}, {}), 1.0))
    # windows: 0/4; 4/8; 4/8 (an empty iteration takes a slot, as in der plot); 7/8; 15/16
    assert reasons[:3] == [None, None, None]
    assert reasons[3] == "success_rate 0.875 over the last 3 iterations >= 0.8"
    assert log.window_success() == (21 / 22, 22)
    # the window survives a checkpoint; older checkpoints without it start empty
    resumed = IterationLog(load_config(None, sets), tmp_path / "q.csv")
    resumed.load_state(log.state())
    assert resumed.recent == [(3, 4), (8, 8), (10, 10)] and resumed.window_success() == log.window_success()
    old = {k: v for k, v in log.state().items() if k != "recent"}
    resumed.load_state(old)
    assert resumed.recent == [] and resumed.window_success() == (0.0, 0)


def test_a_one_iteration_window_is_the_per_iteration_rule(tmp_path) -> None:
    cfg = load_config(None, ["stop.success_rate=0.9", "stop.min_episodes=2"])
    log = IterationLog(cfg, tmp_path / "p.csv")
    cases = ((2, 2, "success_rate 1.000 >= 0.9"), (0, 2, None), (9, 10, "success_rate 0.900 >= 0.9"))
    for wins, n, expect in cases:
        for i in range(n):
            log.add_episode(0.0, 10, i < wins)
        assert log.stop_reason(log.close(_state(), {}, {}), 1.0) == expect


def test_each_iteration_gives_the_demo_shares_of_the_transitions_sampled_since_the_last(tmp_path) -> None:
    log = IterationLog(load_config(None, ["replay.num_shards=2"]), tmp_path / "p.csv")

    def shards(*per_shard: tuple[int, int, int]) -> dict:
        keys = ("agent", "human_demo", "pool_demo")
        return {
            k: {"shard": {"sampled_by_source": dict(zip(keys, c, strict=True))}}
            for k, c in enumerate(per_shard)
        }

    row = log.close(_state(), shards((0, 0, 0), (0, 0, 0)), {})
    assert (row["sampled_human_share"], row["sampled_pool_share"]) == ("", "")  # nothing sampled yet
    row = log.close(_state(), shards((80, 10, 10), (90, 10, 0)), {})
    assert (row["sampled_human_share"], row["sampled_pool_share"]) == (0.1, 0.05)  # 20 and 10 of 200
    row = log.close(_state(), shards((150, 10, 40), (120, 10, 30)), {})  # since: 100 agent, 0 human, 60 pool
    assert (row["sampled_human_share"], row["sampled_pool_share"]) == (0.0, 0.375)
    resumed = IterationLog(load_config(None, ["replay.num_shards=2"]), tmp_path / "q.csv")
    resumed.load_state(log.state())
    row = resumed.close(_state(), shards((200, 10, 90), (120, 10, 30)), {})  # 50 agent, 50 pool since
    assert row["sampled_pool_share"] == 0.5
    row = resumed.close(_state(), shards((3, 0, 1), (0, 0, 0)), {})  # the shards restarted from nothing
    assert row["sampled_pool_share"] == 0.25


def test_samples_per_insert_is_the_ratio_the_shards_hold_when_rate_control_is_on(tmp_path) -> None:
    log = IterationLog(load_config(None, ["replay.num_shards=2"]), tmp_path / "p.csv")
    rate = {"inserted": 1500, "min_size": 500, "sampled": 400}
    shards = {k: {"shard": {"inserted": {"agent": 1500}}, "rate": rate, "samples_refused": 3} for k in (0, 1)}
    row = log.close(_state(samples=99999), shards, {})
    assert row["samples_per_insert"] == 0.4  # 800 counted samples over 2 x (1500 - 500) transitions
    assert row["samples_refused"] == 6
    plain = {k: {"shard": {"inserted": {"agent": 1000}}} for k in (0, 1)}
    assert log.close(_state(samples=4000), plain, {})["samples_per_insert"] == 2.0  # rate control off


def test_replay_ratio_is_trained_samples_per_env_step_and_sets_the_shards_rate(tmp_path) -> None:
    cfg = load_config(None, ["learner.replay_ratio=256"])
    assert cfg.samples_per_insert == 256 and cfg.replay.samples_per_insert is None
    from services.replay.service import rate_limiter

    limiter = rate_limiter(cfg)
    assert limiter is not None and limiter.spi == 256
    log = IterationLog(cfg, tmp_path / "p.csv")
    row = log.close(_state(samples=512_000, env_steps=2000), {}, {})
    assert row["replay_ratio"] == 256.0
    assert log.close(_state(samples=0, env_steps=0), {}, {})["replay_ratio"] == ""
    same = ["learner.replay_ratio=8", "replay.samples_per_insert=8"]
    assert load_config(None, same).samples_per_insert == 8
    with pytest.raises(ConfigError, match="learner.replay_ratio .* and replay.samples_per_insert .* set one"):
        load_config(None, ["learner.replay_ratio=8", "replay.samples_per_insert=4"])
    assert rate_limiter(load_config(None, [])) is None


def test_episode_log_keeps_one_row_per_episode_and_drops_rows_past_a_resumed_checkpoint(tmp_path) -> None:
    path = tmp_path / "episodes.csv"
    log = EpisodeLog(path)
    log.open()
    for i in range(1, 5):
        log.add(i * 1.5, i * 200, "a,b", 0, i, -100.0 * i, 200, i == 4, i)
    log.close_file()
    rows = list(csv.reader(path.read_text().splitlines()))
    assert rows[0] == EPISODE_COLUMNS and len(rows) == 5
    assert rows[1] == ["1.5", "200", "a,b", "0", "1", "-100.0", "200", "0", "1"]
    with open(path, "a") as f:
        f.write("9.0,not-a-number\n")  # a torn line, as a killed learner may leave
    log = EpisodeLog(path)
    log.open(resume_env_steps=400)  # the checkpoint had counted 400 env steps
    log.add(4.0, 600, "a", 0, 3, -1.0, 200, False, 7)
    log.close_file()
    rows = list(csv.DictReader(path.read_text().splitlines()))
    assert [int(r["env_steps"]) for r in rows] == [200, 400, 600]
    EpisodeLog(path).open()  # a fresh run starts the file again
    assert path.read_text().splitlines() == [",".join(EPISODE_COLUMNS)]


def test_sac_temperature_and_entropy_have_columns_left_empty_for_other_learners(tmp_path) -> None:
    log = IterationLog(load_config(None, []), tmp_path / "p.csv")
    log.open()
    sac = {"critic_loss": 0.5, "actor_loss": -1.0, "mean_q": 3.0, "td_abs_mean": 0.25, "alpha": 0.0123456789,
           "entropy": -0.98765}  # fmt: skip
    row = log.close(_state(metrics=sac), {}, {})
    assert (row["td_abs_mean"], row["alpha"], row["entropy"]) == (0.25, 0.012346, -0.9877)
    ddpg = {"critic_loss": 0.5, "actor_loss": -1.0, "mean_q": 3.0, "td_abs_mean": 0.25}
    row = log.close(_state(metrics=ddpg), {}, {})
    assert (row["alpha"], row["entropy"]) == ("", "")
    log.close_file()
    rows = list(csv.DictReader((tmp_path / "p.csv").open()))
    assert rows[0]["alpha"] == "0.012346" and rows[1]["alpha"] == ""


def test_resuming_a_progress_csv_with_other_columns_names_them(tmp_path) -> None:
    path = tmp_path / "progress.csv"
    two = IterationLog(load_config(None, ["replay.num_shards=2"]), path)
    two.open()
    two.close(_state(), {}, {})
    two.close_file()
    one = IterationLog(load_config(None, ["replay.num_shards=1"]), path)
    with pytest.raises(ValueError, match=r"missing \[\], extra \['shard1_size'"):
        one.open(resume_at=1)
    assert len(list(csv.DictReader(path.open()))) == 1  # the refused resume left the file as it was


def test_a_progress_csv_of_an_older_der_resumes_with_the_columns_added_since_left_empty(tmp_path) -> None:
    path = tmp_path / "progress.csv"
    cfg = load_config(None, ["replay.num_shards=1"])
    old_columns = [c for c in progress_columns(1) if c != "q_bound"]  # before issue 33 added it
    log = IterationLog(cfg, path)
    log.open()
    row = log.close(_state(q_bound=15.5), {}, {})
    assert row["q_bound"] == 15.5 and log.close(_state(), {}, {})["q_bound"] == ""  # none known yet
    log.close_file()
    with path.open("w", newline="") as f:
        w = csv.DictWriter(f, fieldnames=old_columns, extrasaction="ignore")
        w.writeheader()
        w.writerow(row)
    resumed = IterationLog(cfg, path)
    assert resumed.open(resume_at=1) == 1
    resumed.close_file()
    rows = list(csv.DictReader(path.open()))
    assert list(rows[0]) == progress_columns(1) and rows[0]["q_bound"] == "" and rows[0]["iteration"] == "1"
