"""`der eval` (issue 10): a checkpoint's deterministic policy on its run's env, against a naive loop over
the same seeds; the Wilson interval by hand; bad requests exit 2 with a message."""

from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np
import pytest
import torch

from der.cli import main
from der.evaluate.checkpoint_policy import load_checkpoint_policy
from der.evaluate.eval import wilson
from services.learner.algorithms.registry import make_learner
from services.learner.checkpoint import save_checkpoint
from shared.config import load_config
from shared.envs import make_env
from shared.normalize import RunningMeanStd
from shared.spec import env_info
from tests.support.paths import REPO

pytestmark = pytest.mark.unit


def _checkpoint(tmp_path: Path, config: str, *sets: str) -> tuple[Path, object]:
    cfg = load_config(str(REPO / "configs" / config), [f"out_dir={tmp_path}", "run_id=ev", *sets])
    info = env_info(cfg.env)
    algo = make_learner(cfg.learner.model_dump(), info.obs_dim, info.act_dim, seed=3)
    norm = RunningMeanStd(info.obs_dim, clip=cfg.learner.obs_clip)
    norm.update(np.random.default_rng(0).normal(size=(50, info.obs_dim)))
    counters = {"iteration": 1, "env_steps": 0, "episodes": 0, "weights_version": 1, "elapsed_s": 0.0}
    return save_checkpoint(cfg.run_dir, "final", algo, norm, counters, cfg), cfg


def test_wilson_interval_by_hand() -> None:
    for k, n in ((0, 10), (5, 10), (10, 10), (3, 20)):
        p, z = k / n, 1.959963984540054
        centre = (p + z * z / (2 * n)) / (1 + z * z / n)
        half = z * math.sqrt(p * (1 - p) / n + z * z / (4 * n * n)) / (1 + z * z / n)
        assert wilson(k, n) == pytest.approx((max(0.0, centre - half), min(1.0, centre + half)))
    assert wilson(0, 10)[0] == pytest.approx(0.0, abs=1e-12) and wilson(10, 10)[1] == pytest.approx(1.0)
    assert wilson(5, 10) == pytest.approx((0.2366, 0.7634), abs=1e-4)


@pytest.mark.parametrize("algorithm", ["ddpg", "sac"])
def test_eval_matches_a_naive_loop_over_the_same_seeds(tmp_path: Path, algorithm: str) -> None:
    ckpt, cfg = _checkpoint(tmp_path, "point-insertion.yaml", f"learner.algorithm={algorithm}")
    out = tmp_path / "report.json"
    assert main(["eval", str(ckpt), "--episodes", "3", "--seed", "7", "--json", str(out)]) == 0
    report = json.loads(out.read_text())
    policy, actions = load_checkpoint_policy(str(ckpt)), env_info(cfg.env).actions
    env = make_env(cfg.env.id, **cfg.env.kwargs)
    returns, wins = [], 0
    for seed in (7, 8, 9):  # the naive loop: reset with the seed, greedy actions in env units, sum rewards
        obs, _ = env.reset(seed=seed)
        total, done, info = 0.0, False, {}
        while not done:
            with torch.no_grad():
                a = policy(np.asarray(obs))
            obs, r, term, trunc, info = env.step(actions.to_env(a))
            total, done = total + float(r), term or trunc
        returns.append(total)
        wins += bool(info.get("is_success"))
    env.close()
    assert [e["return"] for e in report["per_episode"]] == pytest.approx(returns)
    assert report["successes"] == wins and report["episodes"] == 3
    assert report["return_mean"] == pytest.approx(np.mean(returns))
    assert report["success_ci95"] == pytest.approx(list(wilson(wins, 3)))
    assert report["env"] == cfg.env.id and report["success_rule"] == cfg.env.success
    assert report["contact_force_peak_max"] is None  # point-insertion reports no contact force


def test_eval_renders_a_pybullet_episode_and_refuses_bad_requests(tmp_path: Path, capsys) -> None:
    ckpt, _ = _checkpoint(tmp_path, "lap-joint-fast.yaml", "env.kwargs.max_episode_steps=20")
    gif = tmp_path / "ep.gif"
    assert main(["eval", str(ckpt), "--episodes", "1", "--render", str(gif)]) == 0
    assert gif.stat().st_size > 0
    printed = capsys.readouterr().out
    assert "success rate" in printed and "contact force" in printed
    # A point-insertion checkpoint has no renderer; other env dims; no episodes; not a checkpoint.
    pi, _ = _checkpoint(tmp_path / "pi", "point-insertion.yaml")
    assert main(["eval", str(pi), "--episodes", "1", "--render", str(tmp_path / "x.gif")]) == 2
    assert "has no renderer" in capsys.readouterr().err
    assert main(["eval", str(pi), "--config", str(REPO / "configs" / "gymnasium.yaml")]) == 2
    assert "obs/act dims 13/6" in capsys.readouterr().err
    assert main(["eval", str(pi), "--episodes", "0"]) == 2
    bad = tmp_path / "bad.pt"
    bad.write_bytes(b"no")
    assert main(["eval", str(bad)]) == 2
    assert "not a der learner checkpoint" in capsys.readouterr().err
    torch.save({"learner": torch.load(pi, weights_only=False)["learner"],
                "normalizer": RunningMeanStd(13).to_dict()}, bad)  # fmt: skip
    assert main(["eval", str(bad)]) == 2
    assert "--config" in capsys.readouterr().err


class _Payload:
    """Unpickled, it would create a file: what a hostile checkpoint could run."""

    def __init__(self, marker: Path) -> None:
        self.marker = marker

    def __reduce__(self):
        return (Path.touch, (self.marker,))


def test_a_checkpoint_that_would_run_code_when_unpickled_is_refused_and_runs_nothing(tmp_path: Path) -> None:
    marker = tmp_path / "ran"
    path = tmp_path / "hostile.pt"
    torch.save({"learner": {"obs_dim": 3, "act_dim": 1}, "normalizer": _Payload(marker)}, path)
    with pytest.raises(ValueError, match="not a der learner checkpoint"):
        load_checkpoint_policy(str(path))
    assert not marker.exists()
