"""Resume that refuses to forget (issue 36, class 7): `--resume` with no learner checkpoint that loads
refuses to start and leaves the run's files alone; a learner starting afresh takes weights versions
above the run's lease; the feeder's choice of shards is seeded from the learner's RNG, so a resumed
learner's goes on instead of starting over."""

from __future__ import annotations

import subprocess
import sys
from collections.abc import Callable
from pathlib import Path

import pytest

from services.learner.service import LearnerService
from shared.config import RunConfig, config_to_yaml
from shared.protocol.keys import Keys
from shared.service.base import StartRefused
from shared.spec import run_spec
from tests.support.cluster import client_session, running, wait_stat

pytestmark = pytest.mark.integration

REPO = Path(__file__).resolve().parents[2]


def _run_with_history(cfg: RunConfig) -> dict[str, bytes]:
    """The files of a run that trained a while, its only checkpoint damaged; returns them by name."""
    run_dir = cfg.run_dir
    (run_dir / "checkpoints").mkdir(parents=True)
    files = {
        "config.yaml": config_to_yaml(cfg).encode(),
        "progress.csv": b"iteration,env_steps\n1,1000\n2,2000\n",
        "episodes.csv": b"env_steps,success\n200,0\n400,1\n",
        "checkpoints/latest.pt": b"torn: not a checkpoint",
        "checkpoints/weights_version": b"2000\n",
    }
    for name, body in files.items():
        (run_dir / name).write_bytes(body)
    return files


def test_resume_with_no_checkpoint_that_loads_exits_2_saying_what_it_found_and_touches_nothing(
    make_cfg: Callable[..., RunConfig],
) -> None:
    """der-learner --resume over a run whose latest.pt is torn exits 2, names the file and why, points to
    --fresh, and leaves config.yaml, progress.csv and episodes.csv as they were. (On main it started
    afresh: it rewrote config.yaml, truncated both logs and published weights version 1.)"""
    cfg = make_cfg("learner.learning_starts=200")
    files = _run_with_history(cfg)
    config = cfg.run_dir / "config.yaml"
    out = subprocess.run(
        [sys.executable, "-m", "services.learner", str(config), "--run-id", cfg.run_id, "--resume"],
        cwd=REPO, capture_output=True, text=True, timeout=120, stdin=subprocess.DEVNULL,
    )  # fmt: skip
    last = out.stderr.strip().splitlines()[-1] if out.stderr.strip() else ""
    assert out.returncode == 2, out.stdout[-2000:] + out.stderr[-2000:]
    assert "no learner checkpoint to resume from" in last and "latest.pt" in last and "--fresh" in last, last
    for name, body in files.items():
        assert (cfg.run_dir / name).read_bytes() == body, f"{name} was changed"
    # In process, the same refusal comes before anything starts (no feeder process, no session).
    with pytest.raises(StartRefused, match="latest.pt"):
        LearnerService(cfg, run_spec(cfg), resume=True)


def test_a_learner_starting_afresh_takes_versions_above_the_runs_lease(
    make_cfg: Callable[..., RunConfig],
) -> None:
    """With --resume --fresh (nothing loads) and without --resume, the first weights version published is
    above the lease's ceiling, never 1: a worker that followed the earlier learner of this directory
    never sees a version again. (On main both published version 1.)"""
    cfg = make_cfg()
    _run_with_history(cfg)
    versions = []
    for kw in ({"resume": True, "fresh": True}, {}):
        learner = LearnerService(cfg, run_spec(cfg), **kw)
        try:
            learner.open()
            versions.append(learner.version)
        finally:
            learner.close()
    assert versions[0] == 2001 and versions[1] > versions[0], versions  # the first moved the lease up


def test_the_feeders_shard_choices_are_seeded_by_the_learner_and_go_on_after_a_resume(
    make_cfg: Callable[..., RunConfig],
) -> None:
    """Two fresh runs of one seed seed their feeders alike (reproducible); a resumed learner seeds its
    feeder from the RNG its checkpoint restored, so it does not replay the first life's choices. (On main
    every feeder of every life drew from Random(seed + 99).)"""
    first, other = make_cfg("seed=3"), make_cfg("seed=3")
    seeds = []
    for cfg, resume in ((first, False), (first, True), (other, False)):
        learner = LearnerService(cfg, run_spec(cfg), resume=resume)
        with client_session(cfg) as session, running(session, cfg, [learner]):
            s = wait_stat(session, Keys(cfg.run_id), "learner", "0", lambda d: "feeder_seed" in d, 20.0)
            seeds.append(s["feeder_seed"])
            if resume:
                assert s["resumed"] is not None, s
    assert seeds[0] == seeds[2], seeds  # the same seed, the same choices
    assert seeds[1] != seeds[0], seeds  # the resumed life goes on
