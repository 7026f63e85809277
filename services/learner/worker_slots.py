"""The run's global worker indices: each actor id holds one block of them, handed out in order on the
workers' SlotsRequest, and kept in <run_dir>/worker_slots.json (written before it answers), so a
restarted actor, and a restarted learner, keep every block. The noise ladder (services/actor/
noise_ladder.py) gives worker g of the run its exploration noise from its index.

An actor that asks with no more workers than its block has gets its block; with more, a new block at the
end (the old one is left unused: indices are never reused, so no two workers of a run share one).
"""

from __future__ import annotations

import json
import os
import re
from pathlib import Path

from shared.protocol.messages import ACTOR_ID_PATTERN, MAX_ACTOR_WORKERS, MAX_WORKER_SLOTS

FILE_NAME = "worker_slots.json"
_ACTOR_ID = re.compile(ACTOR_ID_PATTERN)


class SlotsError(ValueError):
    """A slots file that cannot be used, or a request that cannot be met; the message names the field."""


class WorkerSlots:
    def __init__(self, path: Path, max_slots: int = MAX_WORKER_SLOTS):
        self.path = Path(path)
        self.max_slots = max_slots
        self.blocks: dict[str, tuple[int, int]] = {}  # actor id -> (first, count)
        self.next_free = 0
        self.regrown = 0  # actors that came back with more workers than their block
        if self.path.exists():
            self._load()

    def _load(self) -> None:
        try:
            data = json.loads(self.path.read_text())
        except (OSError, ValueError) as e:
            raise SlotsError(f"{self.path}: not a readable slots file ({e})") from None
        blocks = data.get("blocks") if isinstance(data, dict) else None
        if not isinstance(blocks, dict):
            raise SlotsError(f"{self.path}: 'blocks' must be an object of actor id -> [first, count]")
        taken: list[tuple[int, int]] = []
        for actor_id, block in blocks.items():
            ints = isinstance(block, list) and len(block) == 2 and all(type(v) is int for v in block)
            ok = (isinstance(actor_id, str) and _ACTOR_ID.match(actor_id) and ints and block[0] >= 0
                  and 1 <= block[1] <= MAX_ACTOR_WORKERS and sum(block) <= self.max_slots)  # fmt: skip
            if not ok:
                raise SlotsError(f"{self.path}: blocks[{str(actor_id)[:80]!r}] = {str(block)[:80]} is not a "
                                 f"block [first >= 0, 1 <= count <= {MAX_ACTOR_WORKERS}] within "
                                 f"{self.max_slots} slots")  # fmt: skip
            taken.append((block[0], block[1]))
            self.blocks[actor_id] = (block[0], block[1])
        taken.sort()
        for (a, n), (b, _) in zip(taken, taken[1:], strict=False):
            if a + n > b:
                raise SlotsError(f"{self.path}: blocks overlap at index {b}")
        self.next_free = max((a + n for a, n in taken), default=0)
        if type(data.get("next_free")) is int and data["next_free"] > self.next_free:
            self.next_free = data["next_free"]  # blocks left behind by regrown actors stay used

    def assign(self, actor_id: str, workers: int) -> tuple[int, int]:
        """(first, count) of `actor_id`'s workers; a new block is written to the file before it is given."""
        if not _ACTOR_ID.match(actor_id):
            raise SlotsError(f"slots_request.actor_id: {actor_id[:80]!r} is not an actor id")
        if not 1 <= workers <= MAX_ACTOR_WORKERS:
            raise SlotsError(f"slots_request.workers: {workers} not in 1..{MAX_ACTOR_WORKERS}")
        held = self.blocks.get(actor_id)
        if held is not None and workers <= held[1]:
            return held[0], workers
        if self.next_free + workers > self.max_slots:
            raise SlotsError(f"slots_request.workers: {workers} more workers would pass the run's "
                             f"{self.max_slots} worker slots ({self.next_free} handed out)")  # fmt: skip
        if held is not None:
            self.regrown += 1
        self.blocks[actor_id] = (self.next_free, workers)
        self.next_free += workers
        self._save()
        return self.blocks[actor_id][0], workers

    def _save(self) -> None:
        body = {"blocks": {k: list(v) for k, v in self.blocks.items()}, "next_free": self.next_free}
        self.path.parent.mkdir(parents=True, exist_ok=True)
        tmp = self.path.with_suffix(".tmp")
        with tmp.open("w") as f:
            json.dump(body, f)
            f.flush()
            os.fsync(f.fileno())
        tmp.replace(self.path)

    def stats(self) -> dict[str, int]:
        return {"actors": len(self.blocks), "handed_out": self.next_free, "regrown": self.regrown}
