"""Actor/critic shapes and the actor weight codec."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from shared.nets import Actor, Critic, actor_state_to_bytes_dict, load_actor_arrays

pytestmark = pytest.mark.unit

torch.set_num_threads(1)


def test_output_shapes_and_range() -> None:
    torch.manual_seed(0)
    actor, critic = Actor(13, 6), Critic(13, 6, (32, 16))
    obs = torch.randn(5, 13) * 100
    action = actor(obs)
    assert action.shape == (5, 6) and bool((action.abs() <= 1).all())
    assert critic(obs, action).shape == (5,)


def test_weight_arrays_round_trip() -> None:
    torch.manual_seed(0)
    source = Actor(13, 6)
    torch.manual_seed(1)
    target = Actor(13, 6)
    arrays = actor_state_to_bytes_dict(source)
    assert all(isinstance(a, np.ndarray) and a.dtype == np.float32 for a in arrays.values())
    assert set(arrays) == set(source.state_dict())
    load_actor_arrays(target, arrays)
    obs = torch.randn(8, 13)
    with torch.no_grad():
        torch.testing.assert_close(source(obs), target(obs), rtol=0, atol=0)
    # The arrays are copies: changing them later must not reach the source network.
    next(iter(arrays.values()))[...] = 0
    assert not all(bool((p == 0).all()) for p in source.parameters())


def test_shape_mismatch_names_parameter_and_shapes() -> None:
    arrays = actor_state_to_bytes_dict(Actor(13, 6, (32, 32)))
    target = Actor(13, 6, (64, 64))
    before = actor_state_to_bytes_dict(target)
    with pytest.raises(ValueError, match=r"'body.0.weight' has shape \(32, 13\), expected \(64, 13\)"):
        load_actor_arrays(target, arrays)
    # Nothing was loaded: validation happens before any parameter changes.
    after = actor_state_to_bytes_dict(target)
    assert all(np.array_equal(before[k], after[k]) for k in before)


def test_missing_unexpected_and_non_finite() -> None:
    actor = Actor(3, 2)
    arrays = actor_state_to_bytes_dict(actor)
    bias = arrays.pop("body.0.bias")
    with pytest.raises(ValueError, match="missing parameters"):
        load_actor_arrays(actor, arrays)
    arrays["body.0.bias"] = bias
    with pytest.raises(ValueError, match="unexpected parameters"):
        load_actor_arrays(actor, {**arrays, "extra": np.zeros(1, np.float32)})
    arrays["body.0.bias"] = np.full_like(bias, np.nan)
    with pytest.raises(ValueError, match="non-finite"):
        load_actor_arrays(actor, arrays)
