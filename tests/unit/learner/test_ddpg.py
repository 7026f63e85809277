"""DDPG learner step against a naive numpy recomputation, target updates, checkpoint round trip."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from services.learner.algorithms.ddpg import DDPG, DDPGConfig
from tests.support.learner_refs import fixed_batch, mlp_numpy

pytestmark = pytest.mark.unit

torch.set_num_threads(1)

OBS, ACT = 5, 2


def _batch(rows: int = 32, seed: int = 0) -> tuple[dict[str, np.ndarray], np.ndarray]:
    return fixed_batch(rows, seed, OBS, ACT)


def test_step_gives_finite_losses_and_one_priority_per_sample() -> None:
    ddpg = DDPG(OBS, ACT, DDPGConfig(hidden=(16, 16)), seed=0)
    batch, weights = _batch(32)
    metrics, priorities = ddpg.update(batch, weights)
    assert set(metrics) == {
        "critic_loss",
        "actor_loss",
        "mean_q",
        "td_abs_mean",
        "samples_trained",
        "target_updates",
    }
    assert all(np.isfinite(v) for v in metrics.values())
    assert priorities.shape == (32,) and priorities.dtype == np.float32
    assert bool((priorities >= 0).all())
    assert metrics["td_abs_mean"] == pytest.approx(float(priorities.mean()), rel=1e-6)
    assert metrics["samples_trained"] == 32 and ddpg.updates == 1
    assert ddpg.act(batch["obs"]).shape == (32, ACT) and ddpg.act(batch["obs"][0]).shape == (ACT,)


def test_td_error_and_critic_loss_match_naive_recomputation() -> None:
    cfg = DDPGConfig(hidden=(16, 8), huber_delta=0.5, critic_loss_coeff=2.0, l2_reg=1e-3)
    ddpg = DDPG(OBS, ACT, cfg, seed=3)
    ddpg.update(*_batch(64, seed=1))  # so online and target networks differ
    ddpg.update_targets()
    ddpg.update(*_batch(64, seed=2))
    state = ddpg.state_dict()
    batch, weights = _batch(64, seed=4)

    next_action = np.tanh(mlp_numpy(state["actor_target"], batch["next_obs"]))
    q_next = mlp_numpy(state["critic_target"], np.concatenate([batch["next_obs"], next_action], 1))[:, 0]
    y = batch["reward"] + batch["discount"] * (1 - batch["done"]) * q_next
    q = mlp_numpy(state["critic"], np.concatenate([batch["obs"], batch["action"]], 1))[:, 0]
    td = q - y
    huber = np.where(np.abs(td) < 0.5, 0.5 * td**2, 0.5 * (np.abs(td) - 0.25))
    l2 = sum(
        0.5 * (v.double().numpy() ** 2).sum() for k, v in state["critic"].items() if k.endswith("weight")
    )
    naive_loss = 2.0 * np.mean(weights * huber) + 1e-3 * l2

    metrics, priorities = ddpg.update(batch, weights)
    np.testing.assert_allclose(priorities, np.abs(td), rtol=1e-4, atol=1e-5)
    assert metrics["critic_loss"] == pytest.approx(naive_loss, rel=1e-5)
    assert metrics["mean_q"] == pytest.approx(q.mean(), rel=1e-5, abs=1e-6)

    # The actor loss uses the pre-step actor against the just-updated critic.
    new_critic = ddpg.state_dict()["critic"]
    pi = np.tanh(mlp_numpy(state["actor"], batch["obs"]))
    q_pi = mlp_numpy(new_critic, np.concatenate([batch["obs"], pi], 1))[:, 0]
    actor_l2 = sum(
        0.5 * (v.double().numpy() ** 2).sum() for k, v in state["actor"].items() if k.endswith("weight")
    )
    assert metrics["actor_loss"] == pytest.approx(-0.1 * q_pi.mean() + 1e-3 * actor_l2, rel=1e-5, abs=1e-6)


def _same(a: torch.nn.Module, b: torch.nn.Module) -> bool:
    return all(
        torch.equal(x, y) for x, y in zip(a.state_dict().values(), b.state_dict().values(), strict=True)
    )


def test_hard_target_update_exactly_at_sample_threshold() -> None:
    ddpg = DDPG(OBS, ACT, DDPGConfig(hidden=(8,), target_update_samples=100, target_tau=None), seed=0)
    assert _same(ddpg.actor, ddpg.actor_target) and _same(ddpg.critic, ddpg.critic_target)
    initial_target = {k: v.clone() for k, v in ddpg.critic_target.state_dict().items()}
    for i in range(1, 4):  # 25, 50, 75 samples
        metrics, _ = ddpg.update(*_batch(25, seed=i))
        assert metrics["target_updates"] == 0
        assert all(torch.equal(initial_target[k], v) for k, v in ddpg.critic_target.state_dict().items())
        assert not _same(ddpg.critic, ddpg.critic_target)
    metrics, _ = ddpg.update(*_batch(25, seed=4))  # exactly 100
    assert metrics["target_updates"] == 1 and metrics["samples_trained"] == 100
    assert _same(ddpg.actor, ddpg.actor_target) and _same(ddpg.critic, ddpg.critic_target)
    for i in range(5, 8):  # 125, 150, 175: no copy until 200 is crossed
        assert ddpg.update(*_batch(25, seed=i))[0]["target_updates"] == 1
    assert ddpg.update(*_batch(40, seed=8))[0]["target_updates"] == 2  # 215 crosses 200
    assert ddpg.update(*_batch(250, seed=9))[0]["target_updates"] == 3  # 465 crosses 300 and 400: one copy


def test_state_dict_is_a_snapshot_and_checks_dimensions() -> None:
    ddpg = DDPG(OBS, ACT, DDPGConfig(hidden=(8,)), seed=0)
    state = ddpg.state_dict()
    ddpg.update(*_batch(16))
    assert not all(torch.equal(state["actor"][k], v) for k, v in ddpg.actor.state_dict().items())
    with pytest.raises(ValueError, match="obs_dim, act_dim"):
        DDPG(OBS + 1, ACT, DDPGConfig(hidden=(8,))).load_state_dict(state)
    with pytest.raises(ValueError, match="hidden"):
        DDPG(OBS, ACT, DDPGConfig(hidden=(16,))).load_state_dict(state)


def test_seed_makes_initial_weights_reproducible() -> None:
    a, b = DDPG(OBS, ACT, seed=5), DDPG(OBS, ACT, seed=5)
    assert _same(a.actor, b.actor) and _same(a.critic, b.critic)
    assert not _same(a.actor, DDPG(OBS, ACT, seed=6).actor)


def test_rejects_bad_batches_and_config() -> None:
    ddpg = DDPG(OBS, ACT, DDPGConfig(hidden=(8,)), seed=0)
    batch, weights = _batch(8)
    bad = dict(batch, reward=batch["reward"].copy())
    bad["reward"][3] = np.nan
    with pytest.raises(ValueError, match="'reward' contains non-finite"):
        ddpg.update(bad, weights)
    with pytest.raises(ValueError, match="'next_obs' has shape"):
        ddpg.update(dict(batch, next_obs=batch["next_obs"][:, :2]), weights)
    with pytest.raises(ValueError, match="missing columns"):
        ddpg.update({k: v for k, v in batch.items() if k != "done"}, weights)
    with pytest.raises(ValueError, match="weights"):
        ddpg.update(batch, np.full(8, np.inf, np.float32))
    with pytest.raises(ValueError, match="weights"):
        ddpg.update(batch, weights[:4])
    assert ddpg.samples_trained == 0
    with pytest.raises(ValueError, match="target_update_samples"):
        DDPGConfig(target_update_samples=0)
    with pytest.raises(ValueError, match="grad_clip"):
        DDPGConfig(grad_clip=-1.0)


def test_a_trusted_update_on_packed_rows_trains_exactly_like_a_checked_one() -> None:
    """checked=True (the learner's feeder validated the batch) and metrics=False skip work, never maths:
    the same parameters and |TD| after each of three steps on packed-row views as on plain arrays (to
    float32 rounding: a strided view may take another BLAS path)."""
    from shared.protocol.transitions import pack_columns

    cfg = DDPGConfig(hidden=(16, 8), l2_reg=1e-3, target_update_samples=40, target_tau=None)
    a, b = DDPG(OBS, ACT, cfg, seed=5), DDPG(OBS, ACT, cfg, seed=5)
    for step in range(3):
        batch, weights = _batch(32, seed=step)
        metrics_a, td_a = a.update(batch, weights)
        metrics_b, td_b = b.update(dict(pack_columns(batch)), weights, checked=True, metrics=step == 2)
        np.testing.assert_allclose(td_a, td_b, rtol=1e-5, atol=1e-6)
        assert (metrics_b == {}) == (step != 2)
    assert metrics_a == pytest.approx(metrics_b, rel=1e-5, abs=1e-6)
    assert a.target_updates == b.target_updates == 2
    for (name, pa), pb in zip(a.critic.state_dict().items(), b.critic.state_dict().values(), strict=True):
        torch.testing.assert_close(pa, pb, rtol=1e-5, atol=1e-6, msg=name)
    for (name, pa), pb in zip(a.actor.state_dict().items(), b.actor.state_dict().values(), strict=True):
        torch.testing.assert_close(pa, pb, rtol=1e-5, atol=1e-6, msg=name)
