"""The run-wide noise ladder against Ape-X's own schedule (per_worker_noise_scale, the naive reference)."""

from __future__ import annotations

import pytest

from services.actor.noise_ladder import ladder_noise_scale, ladder_position
from services.actor.rollout import per_worker_noise_scale

pytestmark = pytest.mark.unit


def _vdc(n: int) -> float:
    """van der Corput base 2, by its definition: the binary digits of n mirrored after the point."""
    digits = bin(n)[2:][::-1]
    return sum(int(d) / 2 ** (k + 1) for k, d in enumerate(digits))


@pytest.mark.parametrize("n", [1, 2, 3, 5, 9, 17, 33])
def test_the_first_n_workers_hold_ape_xs_ladder_of_n_when_n_is_one_more_than_a_power_of_two(n: int) -> None:
    ours = sorted(ladder_noise_scale(0.7, g) for g in range(n))
    ape_x = sorted(per_worker_noise_scale(0.7, i, n) for i in range(n))
    assert ours == pytest.approx(ape_x, rel=1e-12)


def test_positions_are_0_1_then_van_der_corput_and_joining_moves_no_one() -> None:
    assert [ladder_position(g) for g in range(7)] == [0.0, 1.0, 0.5, 0.25, 0.75, 0.125, 0.625]
    for g in range(2, 500):
        assert ladder_position(g) == _vdc(g - 1)
    assert len({ladder_position(g) for g in range(500)}) == 500  # no two workers share a noise level


def test_thirty_workers_spread_over_the_whole_ladder() -> None:
    pos = sorted(ladder_position(g) for g in range(30))
    gaps = [b - a for a, b in zip(pos, pos[1:], strict=False)]
    assert pos[0] == 0.0 and pos[-1] == 1.0
    assert max(gaps) == 1 / 16 and min(gaps) == 1 / 32  # Ape-X's grid of 30: 1/29 each


def test_a_negative_index_is_refused() -> None:
    with pytest.raises(ValueError, match="global worker index"):
        ladder_position(-1)
