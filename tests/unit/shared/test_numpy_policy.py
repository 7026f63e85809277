"""The workers' numpy policy (shared/numpy_policy.py) against the torch nets it stands in for."""

from __future__ import annotations

import subprocess
import sys

import numpy as np
import pytest
import torch

from shared.nets import actor_state_to_bytes_dict, make_policy
from shared.numpy_policy import LOG_STD_MAX, LOG_STD_MIN, NumpyPolicy, policy_shapes
from tests.support.paths import REPO

pytestmark = pytest.mark.unit

torch.set_num_threads(1)
OBS, ACT = 13, 6


@pytest.mark.parametrize("algorithm", ["ddpg", "td3", "sac"])
@pytest.mark.parametrize("hidden", [(64, 64), (7,), (5, 9, 3)])
def test_the_layout_is_the_torch_nets_state_dict(algorithm: str, hidden: tuple[int, ...]) -> None:
    net = make_policy(algorithm, OBS, ACT, hidden)
    expected = {name: tuple(t.shape) for name, t in net.state_dict().items()}
    shapes = policy_shapes(algorithm, OBS, ACT, hidden)
    assert list(shapes) == list(expected) and shapes == expected


def _pair(algorithm: str, hidden: tuple[int, ...], seed: int) -> tuple[torch.nn.Module, NumpyPolicy]:
    torch.manual_seed(seed)
    net = make_policy(algorithm, OBS, ACT, hidden)
    policy = NumpyPolicy(algorithm, OBS, ACT, hidden)
    policy.load(policy.checked(actor_state_to_bytes_dict(net)))
    return net, policy


@pytest.mark.parametrize("algorithm", ["ddpg", "td3", "sac"])
@pytest.mark.parametrize("hidden", [(64, 64), (5, 9, 3)])
def test_actions_match_the_torch_net(algorithm: str, hidden: tuple[int, ...]) -> None:
    net, policy = _pair(algorithm, hidden, seed=3)
    obs = np.random.default_rng(0).normal(0.0, 3.0, (50, OBS)).astype(np.float32)
    with torch.no_grad():
        want = net(torch.from_numpy(obs)).numpy()
    got = np.stack([policy.act(o) for o in obs])  # one observation a step, as a worker acts
    np.testing.assert_allclose(got, want, atol=1e-5)
    np.testing.assert_allclose(policy.act(obs), want, atol=1e-5)  # and a batch
    assert got.dtype == np.float32 and (np.abs(got) <= 1.0).all()


def test_sacs_mean_and_log_std_match_and_are_clamped() -> None:
    net, policy = _pair("sac", (16, 16), seed=4)
    obs = np.random.default_rng(1).normal(0.0, 2.0, (20, OBS)).astype(np.float32)
    with torch.no_grad():
        mu_t, log_std_t = (v.numpy() for v in net.dist(torch.from_numpy(obs)))
    mu, log_std = policy.dist(obs)
    np.testing.assert_allclose(mu, mu_t, atol=1e-5)
    np.testing.assert_allclose(log_std, log_std_t, atol=1e-5)
    # A bias that drives log sigma past both ends of the clamp.
    arrays = actor_state_to_bytes_dict(net)
    last = "body.4.bias"
    arrays[last] = np.concatenate([np.zeros(ACT), np.r_[[1e3] * 3, [-1e3] * 3]]).astype(np.float32)
    net.load_state_dict({k: torch.from_numpy(v) for k, v in arrays.items()})
    policy.load(policy.checked(arrays))
    with torch.no_grad():
        want = net.dist(torch.from_numpy(obs))[1].numpy()
    got = policy.dist(obs)[1]
    np.testing.assert_allclose(got, want)
    assert (got[:, :3] == LOG_STD_MAX).all() and (got[:, 3:] == LOG_STD_MIN).all()


def test_bad_weights_are_refused_naming_the_parameter_and_leave_the_policy_as_it_was() -> None:
    net, policy = _pair("ddpg", (8, 8), seed=5)
    before = policy.act(np.ones(OBS, np.float32))
    good = actor_state_to_bytes_dict(net)
    bad = {
        "missing parameters \\['body.4.bias'\\]": {k: v for k, v in good.items() if k != "body.4.bias"},
        "unexpected parameters \\['extra'\\]": {**good, "extra": np.zeros(1, np.float32)},
        "'body.2.weight' has shape \\(8, 7\\), expected \\(8, 8\\)": {
            **good,
            "body.2.weight": np.zeros((8, 7), np.float32),
        },
        "'body.0.bias' contains non-finite": {**good, "body.0.bias": np.full(8, np.nan, np.float32)},
        "'body.4.weight' contains non-finite": {**good, "body.4.weight": np.full((ACT, 8), np.inf)},
    }
    for match, arrays in bad.items():
        with pytest.raises(ValueError, match=match):
            policy.checked(arrays)
    np.testing.assert_array_equal(policy.act(np.ones(OBS, np.float32)), before)
    # The other algorithm's weights do not fit (SAC's last layer is twice as wide).
    with pytest.raises(ValueError, match="body.4"):
        NumpyPolicy("sac", OBS, ACT, (8, 8)).checked(good)


def test_checked_weights_are_copies() -> None:
    net, policy = _pair("td3", (8,), seed=6)
    arrays = actor_state_to_bytes_dict(net)
    layers = policy.checked(arrays)
    policy.load(layers)
    before = policy.act(np.ones(OBS, np.float32))
    for a in arrays.values():
        a[...] = 0.0
    np.testing.assert_array_equal(policy.act(np.ones(OBS, np.float32)), before)


def test_a_policy_without_weights_and_an_unknown_algorithm_say_so() -> None:
    with pytest.raises(RuntimeError, match="no weights yet"):
        NumpyPolicy("ddpg", OBS, ACT, (8,)).act(np.zeros(OBS, np.float32))
    with pytest.raises(ValueError, match="learner.algorithm"):
        NumpyPolicy("ppo", OBS, ACT, (8,))


def test_the_actor_service_and_its_workers_do_not_import_torch() -> None:
    code = "import sys, services.actor.service, services.actor.worker; sys.exit('torch' in sys.modules)"
    done = subprocess.run([sys.executable, "-c", code], cwd=REPO, capture_output=True, text=True, timeout=60)
    assert done.returncode == 0, f"torch is imported by the actor's modules\n{done.stderr[-2000:]}"
