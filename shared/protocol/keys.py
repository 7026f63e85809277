"""Every Zenoh key expression der uses; nothing else in the code spells "der/...".

All keys live under der/<run_id>/ so several runs can share one Zenoh network.
"""

from __future__ import annotations

import re

ROOT = "der"
_SAFE = re.compile(r"^[A-Za-z0-9_.\-]+$")
ROLES = ("actor", "replay", "pool", "learner", "launcher")
ALIVE_ROLES = ("actor", "worker", "replay", "pool", "learner")  # roles that hold liveliness tokens
MAX_INSTANCE_LEN = 64  # longer instance names in a liveliness key are refused
_INDEX = re.compile(r"^(0|[1-9][0-9]{0,5})$")  # a shard index as der writes it: no sign, no leading zeros


def check_token(value: str, what: str) -> str:
    """Key chunks must not contain key-expression syntax (/, *, $, #, ?)."""
    if not _SAFE.match(value):
        raise ValueError(f"{what} {value!r} may only contain letters, digits, '_', '-', '.'")
    return value


class Keys:
    """Key expressions of one run."""

    def __init__(self, run_id: str):
        self.run_id = check_token(run_id, "run_id")
        self.base = f"{ROOT}/{run_id}"

    # replay shards
    def shard_insert(self, shard_id: int) -> str:
        return f"{self.base}/replay/{shard_id}/insert"

    def shard_priorities(self, shard_id: int) -> str:
        return f"{self.base}/replay/{shard_id}/priorities"

    def shard_sample(self, shard_id: int) -> str:
        return f"{self.base}/replay/{shard_id}/sample"

    def receiver_of(self, key: str) -> str | None:
        """The service an acknowledged message sent on `key` is acked by ("replay/<k>", "pool/0"), as its
        acks name it; None for a key that is no insert key of this run."""
        if key == self.pool_episodes:
            return "pool/0"
        prefix = f"{self.base}/replay/"
        if key.startswith(prefix) and key.endswith("/insert"):
            shard = key[len(prefix) : -len("/insert")]
            return f"replay/{shard}" if _INDEX.match(shard) else None
        return None

    # success pool
    @property
    def pool_episodes(self) -> str:
        return f"{self.base}/pool/episodes"

    @property
    def pool_sample(self) -> str:
        return f"{self.base}/pool/sample"

    # learner
    @property
    def weights(self) -> str:
        return f"{self.base}/learner/weights"

    @property
    def worker_slots(self) -> str:
        """Global worker indices: each worker asks the learner for its actor's block (SlotsRequest)."""
        return f"{self.base}/learner/slots"

    @property
    def progress(self) -> str:
        return f"{self.base}/learner/progress"

    @property
    def done(self) -> str:
        return f"{self.base}/learner/done"

    # actors
    @property
    def episode_metrics(self) -> str:
        return f"{self.base}/actor/metrics"

    @property
    def debug_episodes(self) -> str:
        """debug.integrity: every finished episode, whole, from the workers to the learner."""
        return f"{self.base}/actor/debug/episodes"

    def ack(self, sender: str, incarnation: str) -> str:
        """Acks for one incarnation of a sender: a restarted sender never hears its previous life's."""
        return f"{self.base}/ack/{check_token(sender, 'sender')}/{check_token(incarnation, 'incarnation')}"

    def checkpoint(self, role: str, instance: str) -> str:
        """Checkpoint queryable of a shard or the pool."""
        return f"{self.base}/{role}/{check_token(instance, 'instance')}/checkpoint"

    def stats(self, role: str, instance: str) -> str:
        """Stats queryable of one service instance."""
        return f"{self.base}/{role}/{check_token(instance, 'instance')}/stats"

    # membership (liveliness tokens)
    def alive(self, role: str, instance: str) -> str:
        return f"{self.base}/alive/{role}/{check_token(instance, 'instance')}"

    def alive_role(self, role: str) -> str:
        return f"{self.base}/alive/{role}/*"

    @property
    def alive_all(self) -> str:
        return f"{self.base}/alive/**"

    def parse_alive(self, key: str) -> tuple[str, str] | None:
        """(role, instance) of a liveliness key of this run, or None when it is not one der declares: another
        prefix, other than two chunks after it, an unknown role, an instance with key syntax or over
        MAX_INSTANCE_LEN characters. Liveliness keys come from the network: anyone may declare one."""
        prefix = f"{self.base}/alive/"
        if not key.startswith(prefix):
            return None
        parts = key[len(prefix) :].split("/")
        if len(parts) != 2:
            return None
        role, instance = parts
        if role not in ALIVE_ROLES or len(instance) > MAX_INSTANCE_LEN or not _SAFE.match(instance):
            return None
        return role, instance


def shard_index(instance: str, num_shards: int) -> int | None:
    """The shard index an instance name stands for when it is one of the run's (0..num_shards-1, written
    as der writes it), else None: "01", "+1", "1.0", "evil" and indices past the configured shards are not."""
    if not _INDEX.match(instance):
        return None
    i = int(instance)
    return i if i < num_shards else None


def alive_any_run() -> str:
    """Liveliness keys of every run (for `der status` without a run id)."""
    return f"{ROOT}/*/alive/**"
