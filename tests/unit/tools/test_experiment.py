"""Experiment grids (der/experiments/grid.py, the planning half of der/experiments/cli.py): parsing and
checking a grid file, run names, a run directory's state, what a second invocation starts or resumes."""

from __future__ import annotations

import argparse
import datetime
import json
from pathlib import Path

import pytest

from der.experiments.cli import add_experiment_command, plan, run_command, take_reusable
from der.experiments.grid import (
    GridError,
    config_differences,
    load_grid,
    read_index,
    reusable_run,
    run_names,
    run_state,
    write_index,
)
from der.experiments.timing import eta_text, may_start, median_run_s, parse_until
from der.run.provenance import code_provenance
from shared.config import SUCCESS_STOP, config_to_yaml, load_config
from tests.support.paths import REPO

pytestmark = pytest.mark.unit

BASE = str(REPO / "configs" / "point-insertion.yaml")


def _grid(tmp_path: Path, text: str) -> Path:
    p = tmp_path / "grid.yaml"
    p.write_text(text)
    return p


def test_every_combination_is_a_run_with_its_overrides(tmp_path: Path) -> None:
    g = load_grid(_grid(tmp_path, f"""
base: {BASE}
set: [stop.time_s=30]
grid:
  replay.structure: [none, all_shots_all]
  der.enabled: [true, false]
  seed: [0, 1, 2]
"""))  # fmt: skip
    assert len(g.runs) == 12 and g.keys == ["replay.structure", "der.enabled", "seed"]
    assert g.out == Path("runs/experiments/grid")
    first = g.runs[0]
    assert first.name == "replay.structure-none_der.enabled-true_seed-0"
    assert first.params == {"replay.structure": "none", "der.enabled": True, "seed": 0}
    assert first.overrides == ["stop.time_s=30", "replay.structure=none", "der.enabled=true", "seed=0"]
    assert len({r.name for r in g.runs}) == 12
    cmd = run_command(g, first.name, first.overrides, resume=False)
    assert cmd[1:3] == ["run", BASE] and "run_id=" + first.name in cmd and f"out_dir={g.out}" in cmd
    assert any(c.startswith("bus.hub=tcp/127.0.0.1:") for c in cmd)
    again = run_command(g, first.name, first.overrides, resume=True)
    assert again[1:4] == ["run", "--resume", str(g.out / first.name)]


@pytest.mark.parametrize(
    ("text", "match"),
    [
        ("grid: {seed: [0]}", "base: Field required"),
        (f"base: {BASE}\ngrid: {{}}", "grid: .*at least one key"),
        (f"base: {BASE}\ngrid: {{seed: []}}", "seed: needs at least one value"),
        (f"base: {BASE}\ngrid: {{seed: [1, 1]}}", "seed: a value is listed twice"),
        (f"base: {BASE}\ngrid: {{seed: [0]}}\nset: [nokey]", "set: .*KEY=VALUE"),
        (f"base: {BASE}\ngrid: {{seed: [0]}}\nextra: 1", "extra: Extra inputs"),
        ("base: no/such.yaml\ngrid: {seed: [0]}", "base: no/such.yaml not found"),
        (f"base: {BASE}\ngrid: {{run_id: [a, b]}}", "run_id is set by der experiment"),
        (
            f"base: {BASE}\ngrid: {{replay.structure: [none, sideways]}}",
            "(?s)run replay.structure-sideways: .*replay.structure: Input should be",
        ),
        (f"base: {BASE}\ngrid: {{learner.no_such_key: [1]}}", "no_such_key"),
        ("[1, 2]", "expected a mapping"),
        ("base: [unclosed", "not YAML"),
    ],
)
def test_a_bad_grid_is_refused_naming_the_field_before_any_run(tmp_path: Path, text: str, match: str) -> None:
    with pytest.raises(GridError, match=match):
        load_grid(_grid(tmp_path, text))


def test_names_stay_distinct_when_values_differ_only_in_dropped_characters() -> None:
    names = run_names(["env.kwargs"], [({"a": 1},), ({"a": 2},)])
    assert names == ["env.kwargs-a-1", "env.kwargs-a-2"]
    clash = run_names(["x"], [("a/b",), ("a b",)])
    assert len(set(clash)) == 2


def _done(run_dir: Path, reason: str = "success_rate 0.920 >= 0.9") -> None:
    run_dir.mkdir(parents=True, exist_ok=True)
    (run_dir / "config.yaml").write_text("seed: 0\n")
    (run_dir / "summary.json").write_text(json.dumps({"reason": reason, "env_steps": 1000,
                                                      "best_success_rate": 0.92}))  # fmt: skip


def _checkpointed(run_dir: Path) -> None:
    (run_dir / "checkpoints").mkdir(parents=True, exist_ok=True)
    (run_dir / "config.yaml").write_text("seed: 0\n")
    (run_dir / "checkpoints" / "latest.pt").write_bytes(b"x")


def test_run_state(tmp_path: Path) -> None:
    assert run_state(tmp_path / "a") == "absent"
    _done(tmp_path / "b")
    assert run_state(tmp_path / "b") == "done"
    _done(tmp_path / "c", reason="stopped")  # a Ctrl-C'd run writes a summary too: not done
    assert run_state(tmp_path / "c") == "started"
    _checkpointed(tmp_path / "c")
    assert run_state(tmp_path / "c") == "resumable"
    (tmp_path / "d").mkdir()
    (tmp_path / "d" / "summary.json").write_text("{not json")
    assert run_state(tmp_path / "d") == "started"


def test_a_second_invocation_skips_done_runs_and_needs_resume_for_unfinished(tmp_path: Path) -> None:
    g = load_grid(_grid(tmp_path, f"base: {BASE}\nout: {tmp_path / 'out'}\ngrid: {{seed: [0, 1, 2, 3]}}"))
    names = [r.name for r in g.runs]
    _done(g.out / names[0])
    _checkpointed(g.out / names[1])
    (g.out / names[2]).mkdir(parents=True)  # started, nothing to resume from
    todo, status, blocked = plan(g, resume=False)
    assert status[names[0]]["status"] == "done" and status[names[0]]["env_steps"] == 1000
    assert todo == [(names[3], False)] and blocked == [names[1], names[2]]
    todo, status, blocked = plan(g, resume=True)
    assert todo == [(names[1], True), (names[2], False), (names[3], False)] and not blocked
    index = write_index(g.out, g, status)
    data = read_index(g.out)
    assert index.name == "index.json" and [r["name"] for r in data["runs"]] == names
    assert data["runs"][0]["status"] == "done" and data["runs"][3]["status"] == "pending"
    assert data["runs"][1]["params"] == {"seed": 1} and data["keys"] == ["seed"]
    # A later invocation keeps the exit code the runner recorded for a done run (and only an int one).
    data["runs"][0]["exit_code"] = 0
    _, status, _ = plan(g, resume=True, index=data)
    assert status[names[0]]["exit_code"] == 0
    data["runs"][0]["exit_code"] = "0"
    assert "exit_code" not in plan(g, resume=True, index=data)[1][names[0]]
    (g.out / "index.json").write_text("[")
    with pytest.raises(GridError, match="not a readable index"):
        read_index(g.out)


@pytest.mark.parametrize(
    "path", sorted((REPO / "configs" / "experiments").glob("*.yaml")), ids=lambda p: p.name
)
def test_the_shipped_grids_resolve_every_run(path: Path) -> None:
    g = load_grid(path)  # every run's config resolves (check=True)
    assert g.runs and all("learner.replay_ratio" in " ".join(r.overrides) for r in g.runs)
    if "study" in path.name:  # DER on throughout: its refresh interval and the shard count vary
        assert {r.params["der.refresh_interval"] for r in g.runs} == {250, 1000, 4000}
        assert {r.params["replay.num_shards"] for r in g.runs} == {1, 2, 4}
    elif path.name == "many-workers.yaml":  # 2 workers against 30, the same env steps/s, seeds alternating
        assert [(r.params["actor.workers"], r.params["actor.max_steps_per_s"]) for r in g.runs[:2]] == [
            (2, 150), (30, 10)]  # fmt: skip
        assert [r.params["seed"] for r in g.runs] == [s for s in range(10) for _ in range(2)]
    else:  # the paper's question: DER on against off
        assert {r.params["der.enabled"] for r in g.runs} == {True, False}


def test_a_grid_of_blocks_runs_the_union_of_their_combinations_once_each(tmp_path: Path) -> None:
    g = load_grid(_grid(tmp_path, f"""
base: {BASE}
grid:
  - {{replay.num_shards: [2], der.refresh_interval: [250, 1000], seed: [0, 1]}}
  - {{replay.num_shards: [1, 2], der.refresh_interval: [1000], seed: [0, 1]}}
"""))  # fmt: skip
    assert g.keys == ["replay.num_shards", "der.refresh_interval", "seed"]
    combos = [tuple(r.params.values()) for r in g.runs]
    # (2, 1000, seed) is in both blocks and runs once, where the first block lists it.
    assert combos == [(2, 250, 0), (2, 250, 1), (2, 1000, 0), (2, 1000, 1), (1, 1000, 0), (1, 1000, 1)]
    assert g.runs[4].name == "replay.num-shards-1_der.refresh-interval-1000_seed-0"
    assert g.runs[4].overrides == ["replay.num_shards=1", "der.refresh_interval=1000", "seed=0"]


@pytest.mark.parametrize(
    ("blocks", "match"),
    [
        ("[]", "grid: .*at least one block"),
        ("[{seed: [0]}, {}]", "block 2: needs at least one key"),
        ("[{seed: [0]}, {seed: [1], der.enabled: [true]}]", r"block 2: has keys \['seed', 'der.enabled'\]"),
        ("[{seed: [0, 1]}, {seed: [2, 2]}]", "block 2: seed: a value is listed twice"),
        ("[{seed: [0]}, {seed: []}]", "block 2: seed: needs at least one value"),
    ],
)
def test_a_bad_block_is_refused_naming_it(tmp_path: Path, blocks: str, match: str) -> None:
    with pytest.raises(GridError, match=match):
        load_grid(_grid(tmp_path, f"base: {BASE}\ngrid: {blocks}"))


def _config(**changes: object) -> dict:
    cfg = load_config(BASE, [f"{k}={v}" for k, v in changes.items()], generate_run_id=False)
    return cfg.model_dump(mode="json")


def test_config_differences_pass_over_identity_and_limits_that_bound_neither_run() -> None:
    at_target = {"reason": f"{SUCCESS_STOP} 0.920 >= 0.9", "time_s": 1800.4, "env_steps": 90_000}
    budget = {"reason": "env step budget 90000 reached", "time_s": 900.0, "env_steps": 90_000}
    new = _config(**{"stop.time_s": 3600, "stop.env_steps": 90_000})
    same = _config(run_id="x", out_dir="/elsewhere", **{"bus.hub": "tcp/127.0.0.1:1", "stop.time_s": 3600,
                                                         "stop.env_steps": 90_000})  # fmt: skip
    assert config_differences(new, same, budget) == ([], [])
    # stop.time_s 1800 then, 3600 now: the old run stopped at its target (at 1,800.4 s, also past its own
    # limit, but the success rule is checked first) and under the new limit: the limit bound neither.
    old = _config(**{"stop.time_s": 1800, "stop.env_steps": 90_000})
    assert config_differences(new, old, at_target) == ([], ["stop.time_s"])
    # The same old run stopped by a budget instead: at 900 s it was under both time limits, still harmless;
    assert config_differences(new, old, budget) == ([], ["stop.time_s"])
    # ... but a longer env-step budget would have let it go on: it is another run.
    longer = _config(**{"stop.time_s": 3600, "stop.env_steps": 120_000})
    assert config_differences(longer, old, budget) == (["stop.env_steps"], ["stop.time_s"])
    # A new time limit under what the old run took could stop the new one earlier.
    short = _config(**{"stop.time_s": 1000, "stop.env_steps": 90_000})
    assert config_differences(short, old, at_target) == (["stop.time_s"], [])
    # Any other key is a different run, and so is a key only one of the configs has.
    assert config_differences(new, _config(**{"stop.time_s": 3600, "stop.env_steps": 90_000, "seed": 7}),
                              budget)[0] == ["seed"]  # fmt: skip
    assert config_differences(new, {k: v for k, v in new.items() if k != "der"}, budget)[0][0].startswith(
        "der."
    )


def test_reuse_copies_a_done_run_with_the_same_config_and_runs_the_rest(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    other = load_grid(_grid(tmp_path, f"base: {BASE}\nout: {tmp_path / 'other'}\nset: [stop.time_s=100]\n"
                                      "grid: {seed: [0, 1]}"))  # fmt: skip
    for run in other.runs:  # what der run leaves: the resolved config, a summary naming a stop rule, a log
        cfg = load_config(BASE, [*run.overrides, f"run_id={run.name}", f"out_dir={other.out}"])
        (other.out / run.name).mkdir(parents=True)
        (other.out / run.name / "config.yaml").write_text(config_to_yaml(cfg))
        (other.out / run.name / "summary.json").write_text(
            json.dumps({"reason": f"{SUCCESS_STOP} 0.95 >= 0.9", "time_s": 60.0, "env_steps": 5000})
        )
        (other.out / f"{run.name}.log").write_text(f"log of {run.name}\n")
    (other.out / other.runs[1].name / "summary.json").write_text(
        json.dumps({"reason": "stopped"})
    )  # not done
    g = load_grid(_grid(tmp_path, f"base: {BASE}\nout: {tmp_path / 'new'}\nset: [stop.time_s=200]\n"
                                  "grid: {seed: [0, 1, 2]}"))  # fmt: skip
    todo, status, _ = plan(g, resume=False)
    left, copied = take_reusable(g, todo, [other.out], dry_run=True)
    assert [n for n, _ in left] == ["seed-1", "seed-2"] and not copied and not g.out.exists()
    assert "no code.json, so the code that made it is not known" in capsys.readouterr().out
    (other.out / "seed-0" / "code.json").write_text(json.dumps([{"commit": "0123456789abcdef"}]))
    left, copied = take_reusable(g, todo, [tmp_path / "missing", other.out])
    assert [n for n, _ in left] == ["seed-1", "seed-2"]
    if code_provenance()["commit"]:  # this checkout's commit is named beside the one that made the run
        assert "made at commit 0123456789" in capsys.readouterr().out
    assert copied["seed-0"]["status"] == "done" and copied["seed-0"]["env_steps"] == 5000
    assert copied["seed-0"]["reused_from"] == str(other.out / "seed-0")
    assert (g.out / "seed-0.log").read_text() == "log of seed-0\n"
    assert json.loads((g.out / "seed-0" / "reused.json").read_text())["differs_harmlessly"] == ["stop.time_s"]
    # A later invocation finds the copy done and keeps where it came from.
    todo, status, _ = plan(g, resume=False)
    assert status["seed-0"]["reused_from"] == str(other.out / "seed-0") and len(todo) == 2
    # A run with an unreadable config is passed over, not fatal.
    (other.out / "seed-0" / "config.yaml").write_text("[unclosed")
    assert reusable_run(load_config(BASE, ["stop.time_s=200", "seed=0"]).model_dump(mode="json"),
                        [other.out]) is None  # fmt: skip


def test_the_time_left_is_the_median_done_run_times_the_runs_left() -> None:
    assert eta_text({}, 4, 1) == "" and eta_text({"a": {"status": "running"}}, 4, 1) == ""
    status = {
        "a": {"status": "done", "time_s": 600.0},
        "b": {"status": "done", "time_s": 1800.0},
        "c": {"status": "done", "time_s": 1200},
        "d": {"status": "done"},  # no time: counts as done, not in the median
        "e": {"status": "running"},
        "f": {"status": "failed", "time_s": 5.0},  # not done: left, and not in the median
    }
    assert eta_text(status, 8, 1) == "; about 1 h 20 min left: 4 run(s) at the median 20 min of the 3 done"
    assert eta_text(status, 8, 2) == "; about 40 min left: 4 run(s) at the median 20 min of the 3 done"
    assert eta_text({k: v for k, v in status.items() if v["status"] == "done"}, 4, 1) == ""
    assert eta_text({"a": {"status": "done", "time_s": float("nan")}}, 2, 1) == ""


def test_until_is_the_next_such_time_or_an_iso_one_and_holds_runs_that_would_end_past_it() -> None:
    now = datetime.datetime(2026, 12, 20, 8, 30)
    assert parse_until("09:45", now) == datetime.datetime(2026, 12, 20, 9, 45)
    assert parse_until("8:15", now) == datetime.datetime(2026, 12, 21, 8, 15)  # passed today: tomorrow's
    assert parse_until("2026-12-20T09:30", now) == datetime.datetime(2026, 12, 20, 9, 30)
    aware = parse_until("2026-12-20T09:30+00:00", now)
    assert aware.tzinfo is None  # a zone is turned into local time, as datetime.now() gives
    for bad in ("25:00", "9.30", "tomorrow", ""):
        with pytest.raises(ValueError, match="--until: expected HH:MM or an ISO date"):
            parse_until(bad, now)
    until = datetime.datetime(2026, 12, 20, 9, 30)
    assert may_start(None, now, 10_000.0)
    assert may_start(until, now, None) and not may_start(until, until + datetime.timedelta(seconds=1), None)
    assert may_start(until, now, 3600.0) and not may_start(until, now, 3601.0)
    assert median_run_s({"a": {"status": "done", "time_s": 10}, "b": {"status": "failed", "time_s": 1},
                         "c": {"status": "done", "time_s": 30.0}}) == 20.0  # fmt: skip
    assert median_run_s({"a": {"status": "running"}}) is None


def test_a_grid_past_its_until_starts_nothing_and_says_how_to_go_on(tmp_path: Path, capsys) -> None:
    grid = _grid(tmp_path, f"base: {BASE}\nout: {tmp_path / 'out'}\ngrid: {{seed: [0, 1]}}")
    parser = argparse.ArgumentParser(prog="der")
    add_experiment_command(parser.add_subparsers())
    args = parser.parse_args(["experiment", str(grid), "--until", "2000-01-01T00:00"])
    assert args.func(args) == 0
    out = capsys.readouterr().out
    assert "--until 2000-01-01 00:00: not starting the 2 run(s) left (it has passed)" in out
    assert f"2 run(s) left for later (--until): continue with der experiment {grid}" in out
    assert [r["status"] for r in read_index(tmp_path / "out")["runs"]] == ["pending", "pending"]
    assert not (tmp_path / "out" / "seed-0").exists()
    args = parser.parse_args(["experiment", str(grid), "--until", "soon"])
    assert args.func(args) == 2 and "--until: expected HH:MM" in capsys.readouterr().err
