"""Actor/critic shapes and the actor weight codec (what the workers check before loading weights is
shared/numpy_policy.py's, tests/unit/shared/test_numpy_policy.py)."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from shared.nets import Actor, Critic, actor_state_to_bytes_dict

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
    target.load_state_dict({k: torch.from_numpy(v.copy()) for k, v in arrays.items()})
    obs = torch.randn(8, 13)
    with torch.no_grad():
        torch.testing.assert_close(source(obs), target(obs), rtol=0, atol=0)
    # The arrays are copies: changing them later must not reach the source network.
    next(iter(arrays.values()))[...] = 0
    assert not all(bool((p == 0).all()) for p in source.parameters())
