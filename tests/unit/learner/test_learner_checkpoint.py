"""Learner checkpoints for resume: the newest that loads wins, damaged ones are refused; the version lease."""

from __future__ import annotations

import pytest

from services.learner.algorithms.ddpg import DDPG
from services.learner.checkpoint import VersionLease, load_resume_state, save_checkpoint
from shared.config import load_config
from shared.normalize import RunningMeanStd

pytestmark = pytest.mark.unit


def _save(run_dir, name: str, iteration: int, elapsed: float = 1.0):
    ddpg = DDPG(3, 2)
    counters = {
        "iteration": iteration,
        "env_steps": 10,
        "episodes": 1,
        "weights_version": 5,
        "elapsed_s": elapsed,
    }
    return save_checkpoint(run_dir, name, ddpg, RunningMeanStd(3), counters, load_config(None, []))


def test_the_furthest_checkpoint_is_resumed_and_a_damaged_one_refused(tmp_path) -> None:
    assert load_resume_state(tmp_path) == (None, None, [])
    _save(tmp_path, "iter_00010", 10)
    latest = _save(tmp_path, "latest", 12)
    _save(tmp_path, "final", 12, elapsed=2.0)
    path, state, refused = load_resume_state(tmp_path)
    assert path.name == "final.pt" and refused == []  # same iteration, further on in time
    (tmp_path / "checkpoints" / "final.pt").write_bytes(b"not a checkpoint")
    path, state, refused = load_resume_state(tmp_path)
    assert path == latest and state["counters"]["iteration"] == 12
    assert len(refused) == 1 and refused[0].startswith("final.pt: ")
    latest.write_bytes(latest.read_bytes()[:100])  # truncated
    path, state, refused = load_resume_state(tmp_path)
    assert path.name == "iter_00010.pt" and len(refused) == 2
    (tmp_path / "checkpoints" / "iter_00010.pt").write_bytes(b"")
    path, state, refused = load_resume_state(tmp_path)  # nothing loads: each file and why
    assert path is None and state is None and [r.split(":")[0] for r in refused] == [
        "latest.pt", "final.pt", "iter_00010.pt"]  # fmt: skip


def test_version_lease_keeps_versions_above_every_earlier_life(tmp_path) -> None:
    path = tmp_path / "weights_version"
    lease = VersionLease(path, block=10)
    for v in range(1, 26):
        lease.reserve(v)
    assert lease.ceiling == 31 and int(path.read_text()) == 31  # moved up 3 times, not 25
    again = VersionLease(path, block=10)
    assert again.start_after(3) == 31 and again.start_after(40) == 40
    path.write_text("garbage")
    with pytest.raises(ValueError, match="not a version number"):
        VersionLease(path)
