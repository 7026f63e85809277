"""TD3 and SAC learner steps against naive float64 numpy recomputations on fixed batches; Polyak targets,
the delayed actor, the temperature step, checkpoints, and the config plumbing shared by all three."""

from __future__ import annotations

import io
import math

import numpy as np
import pytest
import torch

from services.learner.algorithms.ddpg import DDPG, DDPGConfig
from services.learner.algorithms.registry import make_learner
from services.learner.algorithms.sac import SAC, SACConfig
from services.learner.algorithms.td3 import TD3, TD3Config
from shared.config import RunConfig
from shared.nets import GaussianActor, make_policy, squashed_sample
from shared.numpy_policy import NumpyPolicy
from tests.support.learner_refs import fixed_batch, huber, l2_of, mlp_numpy

pytestmark = pytest.mark.unit

torch.set_num_threads(1)

OBS, ACT = 5, 2


def _batch(rows: int = 32, seed: int = 0):
    return fixed_batch(rows, seed, OBS, ACT)


def _twin(state: dict[str, torch.Tensor], obs: np.ndarray, act: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    x = np.concatenate([obs, act], 1)
    return mlp_numpy(state, x, "q1.body")[:, 0], mlp_numpy(state, x, "q2.body")[:, 0]


def _randn_like_learner(learner, shape: tuple[int, ...]) -> list[np.ndarray]:
    """The standard normals the learner's generator will draw next, for each shape in turn (read from a
    copy of its state, so the learner itself is not advanced)."""
    g = torch.Generator()
    g.set_state(learner.generator.get_state())
    return [torch.randn(s, generator=g).double().numpy() for s in shape]


# ---- TD3 -----------------------------------------------------------------------------------------
def _trained_td3(cfg: TD3Config) -> TD3:
    td3 = TD3(OBS, ACT, cfg, seed=3)
    for i in range(3):  # so online and target networks differ
        td3.update(*_batch(64, seed=i))
    return td3


def test_td3_target_takes_the_smaller_critic_of_a_smoothed_target_action() -> None:
    cfg = TD3Config(hidden=(16, 8), huber_delta=0.5, l2_reg=1e-3, target_tau=0.05)
    td3 = _trained_td3(cfg)
    state = td3.state_dict()
    batch, weights = _batch(64, seed=7)
    (eps,) = _randn_like_learner(td3, [(64, ACT)])
    noise = np.clip(0.2 * eps, -0.5, 0.5)
    a_next = np.clip(np.tanh(mlp_numpy(state["actor_target"], batch["next_obs"])) + noise, -1, 1)
    q1_next, q2_next = _twin(state["critic_target"], batch["next_obs"], a_next)
    y = batch["reward"] + batch["discount"] * (1 - batch["done"]) * np.minimum(q1_next, q2_next)
    q1, q2 = _twin(state["critic"], batch["obs"], batch["action"])
    loss = np.mean(weights * (huber(q1 - y, 0.5) + huber(q2 - y, 0.5))) + 1e-3 * l2_of(state["critic"])

    metrics, priorities = td3.update(batch, weights)
    np.testing.assert_allclose(priorities, np.maximum(np.abs(q1 - y), np.abs(q2 - y)), rtol=1e-4, atol=1e-5)
    assert metrics["critic_loss"] == pytest.approx(loss, rel=1e-5)
    assert metrics["mean_q"] == pytest.approx(q1.mean(), rel=1e-5, abs=1e-6)


def test_td3_mse_loss_and_no_smoothing() -> None:
    td3 = _trained_td3(TD3Config(hidden=(8,), critic_loss="mse", target_noise=0.0, l2_reg=0.0))
    state = td3.state_dict()
    batch, weights = _batch(32, seed=9)
    a_next = np.tanh(mlp_numpy(state["actor_target"], batch["next_obs"]))
    y = batch["reward"] + batch["discount"] * (1 - batch["done"]) * np.minimum(
        *_twin(state["critic_target"], batch["next_obs"], a_next)
    )
    q1, q2 = _twin(state["critic"], batch["obs"], batch["action"])
    metrics, _ = td3.update(batch, weights)
    mse = np.mean(weights * ((q1 - y) ** 2 + (q2 - y) ** 2))
    assert metrics["critic_loss"] == pytest.approx(mse, rel=1e-5)


def test_td3_actor_and_polyak_targets_move_every_policy_delay_steps() -> None:
    tau = 0.1
    td3 = TD3(OBS, ACT, TD3Config(hidden=(8,), policy_delay=3, target_tau=tau), seed=0)
    actor_before = {k: v.clone() for k, v in td3.actor.state_dict().items()}
    target_before = {k: v.clone() for k, v in td3.critic_target.state_dict().items()}
    for i in range(1, 6):
        before_actor = {k: v.clone() for k, v in td3.actor.state_dict().items()}
        before_target = {k: v.clone() for k, v in td3.critic_target.state_dict().items()}
        td3.update(*_batch(16, seed=i))
        moved = not all(torch.equal(before_actor[k], v) for k, v in td3.actor.state_dict().items())
        assert moved == (i % 3 == 0), f"update {i}"
        after = td3.critic_target.state_dict()
        target_moved = not all(torch.equal(before_target[k], v) for k, v in after.items())
        assert target_moved == (i % 3 == 0)
        if i % 3 == 0:  # target <- (1 - tau) target + tau online, after this step's critic update
            online = td3.critic.state_dict()
            for k, v in td3.critic_target.state_dict().items():
                torch.testing.assert_close(v, (1 - tau) * before_target[k] + tau * online[k])
    assert td3.target_updates == 1
    assert not all(torch.equal(actor_before[k], v) for k, v in td3.actor.state_dict().items())
    assert not all(torch.equal(target_before[k], v) for k, v in td3.critic_target.state_dict().items())


def test_td3_hard_targets_count_trained_samples() -> None:
    td3 = TD3(
        OBS, ACT, TD3Config(hidden=(8,), policy_delay=2, target_update_samples=60, target_tau=None), seed=0
    )
    counts = [td3.update(*_batch(20, seed=i))[0]["target_updates"] for i in range(6)]
    # As DDPG's, a hard copy follows each multiple of 60 trained samples, but only on an actor step
    # (updates 2, 4, 6, ...): 60 is passed at update 3 and copied at 4, 120 at update 6 itself.
    assert counts == [0, 0, 0, 1, 1, 2]
    torch.testing.assert_close(td3.critic_target.state_dict(), td3.critic.state_dict())
    torch.testing.assert_close(td3.actor_target.state_dict(), td3.actor.state_dict())
    counts = [td3.update(*_batch(20, seed=i))[0]["target_updates"] for i in range(6, 8)]
    assert counts == [2, 2]


# ---- SAC -----------------------------------------------------------------------------------------
def _gaussian(state: dict[str, torch.Tensor], obs: np.ndarray, eps: np.ndarray):
    out = mlp_numpy(state, obs)
    mu, log_std = out[:, :ACT], np.clip(out[:, ACT:], -20.0, 2.0)
    u = mu + np.exp(log_std) * eps
    a = np.tanh(u)
    logp = (-0.5 * eps**2 - log_std - 0.5 * math.log(2 * math.pi)).sum(1) - np.log(1 - a**2).sum(1)
    return a, logp


def test_sac_soft_target_actor_loss_and_temperature_step() -> None:
    cfg = SACConfig(hidden=(16, 8), critic_loss="mse", l2_reg=0.0, init_alpha=0.5, target_tau=0.01,
                    alpha_lr=3e-3)  # fmt: skip
    sac = SAC(OBS, ACT, cfg, seed=1)
    for i in range(3):
        sac.update(*_batch(64, seed=i))
    state = sac.state_dict()
    alpha = float(np.exp(state["log_alpha"].double().numpy()))
    batch, weights = _batch(64, seed=8)
    eps_next, eps_now = _randn_like_learner(sac, [(64, ACT), (64, ACT)])
    a_next, logp_next = _gaussian(state["actor"], batch["next_obs"], eps_next)
    q1n, q2n = _twin(state["critic_target"], batch["next_obs"], a_next)
    y = batch["reward"] + batch["discount"] * (1 - batch["done"]) * (np.minimum(q1n, q2n) - alpha * logp_next)
    q1, q2 = _twin(state["critic"], batch["obs"], batch["action"])

    metrics, priorities = sac.update(batch, weights)
    np.testing.assert_allclose(priorities, np.maximum(np.abs(q1 - y), np.abs(q2 - y)), rtol=1e-4, atol=1e-5)
    mse = np.mean(weights * ((q1 - y) ** 2 + (q2 - y) ** 2))
    assert metrics["critic_loss"] == pytest.approx(mse, rel=1e-5)
    assert metrics["alpha"] == pytest.approx(alpha, rel=1e-6)

    # The actor loss: the pre-step policy against the just-updated critics, times actor_loss_coeff.
    new = sac.state_dict()
    a_pi, logp = _gaussian(state["actor"], batch["obs"], eps_now)
    q_pi = np.minimum(*_twin(new["critic"], batch["obs"], a_pi))
    assert metrics["actor_loss"] == pytest.approx(0.1 * np.mean(alpha * logp - q_pi), rel=1e-4, abs=1e-6)
    assert metrics["entropy"] == pytest.approx(-logp.mean(), rel=1e-4, abs=1e-6)
    # log alpha: one Adam step on -(log_alpha * (log pi + target_entropy)).mean(), whose gradient is
    # -(mean log pi - act_dim); Adam's step k moves by lr * m_hat / (sqrt(v_hat) + eps), here from the
    # moments of four steps, so only its direction is checked exactly and its size against the lr.
    grad = -(logp.mean() - ACT)
    change = float(new["log_alpha"]) - float(state["log_alpha"])
    assert abs(change) <= 3e-3 * 1.01 and abs(change) > 0
    assert np.sign(change) == -np.sign(grad) or abs(grad) < 1e-3


def test_sac_fixed_temperature_and_target_entropy() -> None:
    sac = SAC(OBS, ACT, SACConfig(hidden=(8,), learn_alpha=False, init_alpha=0.2), seed=0)
    assert sac.target_entropy == -ACT
    for i in range(3):
        metrics, _ = sac.update(*_batch(16, seed=i))
    assert sac.alpha == pytest.approx(0.2) and metrics["alpha"] == pytest.approx(0.2)
    assert SAC(OBS, ACT, SACConfig(hidden=(8,), target_entropy=-0.5)).target_entropy == -0.5


def test_squashed_gaussian_log_prob_matches_torch_distributions() -> None:
    mu = torch.tensor([[0.3, -1.2], [2.5, 0.0]], dtype=torch.float64)
    log_std = torch.tensor([[-0.5, 0.4], [-2.0, 1.0]], dtype=torch.float64)
    eps = torch.tensor([[0.7, -1.1], [0.2, 2.3]], dtype=torch.float64)
    a, logp = squashed_sample(mu, log_std, eps)
    ref = torch.distributions.TransformedDistribution(
        torch.distributions.Normal(mu, log_std.exp()), [torch.distributions.TanhTransform()]
    )
    torch.testing.assert_close(a, torch.tanh(mu + log_std.exp() * eps))
    torch.testing.assert_close(logp, ref.log_prob(a).sum(-1), rtol=1e-6, atol=1e-6)
    # Far in the tail tanh(u) rounds to 1: the stable form stays finite where log(1 - a^2) would not.
    _, far = squashed_sample(torch.tensor([[30.0]]), torch.tensor([[0.0]]), torch.tensor([[0.0]]))
    assert torch.isfinite(far).all()


def test_gaussian_actor_acts_with_tanh_of_its_mean_and_clamps_log_std() -> None:
    actor = GaussianActor(OBS, ACT, (8,))
    with torch.no_grad():
        actor.body[-1].bias[ACT:] = 50.0  # a huge log std is clamped to 2
        obs = torch.randn(4, OBS)
        mu, log_std = actor.dist(obs)
        torch.testing.assert_close(actor(obs), torch.tanh(mu))
        assert torch.all(log_std == 2.0)
        a, logp = actor.sample(obs, torch.Generator().manual_seed(0))
    assert a.shape == (4, ACT) and logp.shape == (4,) and torch.all(a.abs() <= 1)


# ---- shared ----------------------------------------------------------------------------------------
@pytest.mark.parametrize(
    "cls, cfg_cls, targets",
    [(DDPG, DDPGConfig, {"target_tau": None, "target_update_samples": 64}), (DDPG, DDPGConfig, {}),
     (TD3, TD3Config, {}), (SAC, SACConfig, {})],
)  # fmt: skip
def test_checkpoint_round_trip_continues_identically(cls, cfg_cls, targets) -> None:
    """Optimiser moments, targets, counters and the noise generator all come back."""
    cfg = cfg_cls(hidden=(16,), grad_clip=1.0, **targets)
    a = cls(OBS, ACT, cfg, seed=0)
    for i in range(3):
        a.update(*_batch(32, seed=i))
    buffer = io.BytesIO()
    torch.save(a.state_dict(), buffer)
    buffer.seek(0)
    b = cls(OBS, ACT, cfg, seed=42)
    b.load_state_dict(torch.load(buffer, weights_only=True))
    batch, weights = _batch(32, seed=11)
    for _ in range(2):  # the noise generator came back too: TD3's and SAC's next draws are the same
        m1, p1 = a.update(batch, weights)
        m2, p2 = b.update(batch, weights)
        assert m1 == m2
        np.testing.assert_array_equal(p1, p2)
    np.testing.assert_array_equal(a.act(batch["obs"]), b.act(batch["obs"]))


def test_a_checkpoint_of_another_algorithm_is_refused() -> None:
    state = TD3(OBS, ACT, TD3Config(hidden=(8,))).state_dict()
    with pytest.raises(ValueError, match="algorithm is 'td3', expected 'sac'"):
        SAC(OBS, ACT, SACConfig(hidden=(8,))).load_state_dict(state)
    with pytest.raises(TypeError, match="TD3Config"):
        TD3(OBS, ACT, SACConfig())


@pytest.mark.parametrize("algorithm", ["ddpg", "td3", "sac"])
def test_the_run_config_builds_each_learner_and_its_workers_policy(algorithm: str) -> None:
    lc = RunConfig(learner={"algorithm": algorithm, "hidden": [16, 16], "target_tau": 0.005,
                            "policy_delay": 3, "init_alpha": 0.3}).learner  # fmt: skip
    learner = make_learner(lc.model_dump(), OBS, ACT, seed=0)
    assert learner.algorithm == algorithm and learner.cfg.hidden == (16, 16)
    assert learner.cfg.target_tau == 0.005
    if algorithm == "td3":
        assert learner.cfg.policy_delay == 3
    if algorithm == "sac":
        assert learner.alpha == pytest.approx(0.3)
    # The published weights load into the policy the workers act with for the same algorithm, and only
    # that; and into the torch net `der render` and `der evaluate` build.
    workers = NumpyPolicy(algorithm, OBS, ACT, (16, 16))
    workers.load(workers.checked(learner.actor_weights()))
    with pytest.raises(ValueError, match="actor weights"):
        other_algorithm = "sac" if algorithm != "sac" else "ddpg"
        NumpyPolicy(other_algorithm, OBS, ACT, (16, 16)).checked(learner.actor_weights())
    policy = make_policy(algorithm, OBS, ACT, (16, 16))
    policy.load_state_dict({k: torch.from_numpy(v) for k, v in learner.actor_weights().items()})
    other = make_policy("sac" if algorithm != "sac" else "ddpg", OBS, ACT, (16, 16))
    with pytest.raises(RuntimeError):
        other.load_state_dict({k: torch.from_numpy(v) for k, v in learner.actor_weights().items()})
    with pytest.raises(ValueError, match="learner.algorithm"):
        make_policy("ppo", OBS, ACT, (8,))


def test_bad_settings_name_the_field() -> None:
    with pytest.raises(ValueError, match="target_tau"):
        DDPGConfig(target_tau=1.5)
    with pytest.raises(ValueError, match="critic_loss"):
        DDPGConfig(critic_loss="l1")  # type: ignore[arg-type]
    with pytest.raises(ValueError, match="policy_delay"):
        TD3Config(policy_delay=0)
    with pytest.raises(ValueError, match="init_alpha"):
        SACConfig(init_alpha=0.0)
    from shared.config import ConfigError, load_config

    with pytest.raises(ConfigError, match="learner.algorithm"):
        load_config(None, ["learner.algorithm=ppo"])
    with pytest.raises(ConfigError, match="learner.target_tau"):
        load_config(None, ["learner.target_tau=0"])
