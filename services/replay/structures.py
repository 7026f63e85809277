"""Which human demos each replay shard preloads, for the four replay structures of the DER paper."""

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
