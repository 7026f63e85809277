"""The demo zone of a replay shard: which human demos each shard preloads (the four replay structures of
the DER paper) and how many slots the zone takes beside the agent ring."""

from __future__ import annotations

STRUCTURES = ("none", "one_shot_all", "all_shots_all", "one_shot_each")


def demos_for_shard(structure: str, shard_id: int, num_shards: int, num_demos: int) -> list[int]:
    """Indices of the human demos shard shard_id of num_shards preloads under structure.

    none: no demos; one_shot_all: demo 0 in every shard; all_shots_all: every demo in every shard;
    one_shot_each: shard k gets demo k, a different one per shard; with fewer demos than shards the demos
    go round-robin (shard k gets demo k % num_demos), so some shards share one.
    """
    if structure not in STRUCTURES:
        raise ValueError(f"unknown replay structure {structure!r}; valid: {', '.join(STRUCTURES)}")
    if num_shards < 1:
        raise ValueError(f"num_shards must be >= 1, got {num_shards}")
    if not 0 <= shard_id < num_shards:
        raise ValueError(f"shard_id must lie in [0, {num_shards}), got {shard_id}")
    if num_demos < 0:
        raise ValueError(f"num_demos must be >= 0, got {num_demos}")
    if structure == "none":
        return []
    if num_demos == 0:
        raise ValueError(f"replay structure {structure!r} needs at least one human demo, got num_demos=0")
    if structure == "one_shot_all":
        return [0]
    if structure == "all_shots_all":
        return list(range(num_demos))
    return [shard_id % num_demos]


def zone_plan(lengths: list[int], *, capacity: int, demo_capacity: int, episode_room: int,
              der_enabled: bool, protect: bool) -> tuple[int, int]:  # fmt: skip
    """(zone capacity, reserved slots C) of a shard that preloads human demos of these lengths.

    C = max(demo_capacity, sum(lengths) + episode_room) slots come before the agent ring in both arms, so
    the agent ring (capacity - C) does not depend on DER. DER on: the zone is the C slots (every demo, and
    room for a pool episode of episode_room after them). DER off: the zone is the demos alone. ValueError,
    naming the sizes, when C is more than half the shard, or when protected demos would leave the FIFO
    no room for an episode as long as the longest demo. Pure, so `der run --check` asks the same question
    before any shard runs.
    """
    total = sum(lengths)
    reserved = max(int(demo_capacity), total + int(episode_room))
    if reserved > capacity // 2:
        raise ValueError(
            f"the demo zone needs {reserved} slots (human demos {total} + room for a pool episode "
            f"{episode_room}, at least demo_capacity {demo_capacity}), more than half the shard "
            f"({capacity // 2} of {capacity}): raise replay.capacity_total or load fewer demos"
        )
    if der_enabled and protect and lengths and reserved - total < max(lengths):
        raise ValueError(
            f"protected human demos hold {total} transitions; the zone of {reserved} "
            f"must keep room for one more episode of {max(lengths)} (the longest demo)"
        )
    return (reserved if der_enabled else total), reserved
