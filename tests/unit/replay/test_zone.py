"""What every shard preloads under the four replay structures of the DER paper."""

from __future__ import annotations

import pytest

from services.replay.zone import STRUCTURES, demos_for_shard

pytestmark = pytest.mark.unit


def _all(structure: str, num_shards: int, num_demos: int) -> list[list[int]]:
    return [demos_for_shard(structure, k, num_shards, num_demos) for k in range(num_shards)]


def test_structures_constant() -> None:
    assert STRUCTURES == ("none", "one_shot_all", "all_shots_all", "one_shot_each")


def test_none() -> None:
    assert _all("none", 6, 6) == [[]] * 6
    assert _all("none", 3, 0) == [[]] * 3


def test_one_shot_all() -> None:
    assert _all("one_shot_all", 6, 6) == [[0]] * 6


def test_all_shots_all() -> None:
    assert _all("all_shots_all", 6, 6) == [list(range(6))] * 6
    assert _all("all_shots_all", 2, 3) == [[0, 1, 2], [0, 1, 2]]


def test_one_shot_each_gives_each_shard_a_different_demo() -> None:
    held = _all("one_shot_each", 6, 6)
    assert held == [[k] for k in range(6)]
    assert len({d for (d,) in held}) == 6
    assert _all("one_shot_each", 3, 6) == [[0], [1], [2]]


def test_one_shot_each_round_robin_with_fewer_demos() -> None:
    assert _all("one_shot_each", 5, 2) == [[0], [1], [0], [1], [0]]


@pytest.mark.parametrize(
    ("args", "match"),
    [
        (("bogus", 0, 1, 1), "valid: none, one_shot_all, all_shots_all, one_shot_each"),
        (("none", 3, 3, 1), "shard_id"),
        (("none", 0, 0, 1), "num_shards"),
        (("one_shot_all", 0, 1, -1), "num_demos"),
        (("one_shot_each", 0, 2, 0), "at least one human demo"),
    ],
)
def test_bad_arguments_raise(args: tuple, match: str) -> None:
    with pytest.raises(ValueError, match=match):
        demos_for_shard(*args)
