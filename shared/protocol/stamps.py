"""Row stamps of the data-integrity debug mode (`debug.integrity`, issue 33): which sender's episode, and
which step of it, an n-step row claims to be. Pure numpy.

A stamp is three int64: the sender key (a 63-bit hash of the worker's sender id and incarnation), the
episode id (the worker's count, as EpisodeMetrics and EpisodeRecord carry it) and the step t of the row's
first observation. Workers stamp the rows they send, shards keep a stamp beside each slot and hand it out
with every sample, and the learner checks each sampled row against the episode the worker also sent it
(services/learner/feed/integrity.py). Rows nobody stamped (human demos, shards restored from disk) carry
NO_STAMP.
"""

from __future__ import annotations

import hashlib

import numpy as np

STAMP_FIELDS = ("sender", "episode", "step")
STAMP_WIDTH = len(STAMP_FIELDS)
NO_STAMP = -1


def sender_key(sender: str, incarnation: str) -> int:
    """A non-negative 63-bit key of one sender incarnation (the same in every process)."""
    digest = hashlib.blake2b(f"{sender}/{incarnation}".encode(), digest_size=8).digest()
    return int.from_bytes(digest, "little") & (2**63 - 1)


def episode_stamps(key: int, episode_id: int, first_step: int, rows: int) -> np.ndarray:
    """Stamps of `rows` consecutive rows of one episode, from step `first_step` on: int64 [rows, 3]."""
    out = np.empty((rows, STAMP_WIDTH), dtype=np.int64)
    out[:, 0] = key
    out[:, 1] = episode_id
    out[:, 2] = np.arange(first_step, first_step + rows, dtype=np.int64)
    return out


def no_stamps(rows: int) -> np.ndarray:
    """Stamps of `rows` rows nobody stamped."""
    return np.full((rows, STAMP_WIDTH), NO_STAMP, dtype=np.int64)
