"""The learner's side of the data-integrity debug mode (`debug.integrity`, issue 33): every sampled row
is checked against the episode its stamp names (shared/protocol/stamps.py). Pure numpy, no transport.

Workers send each finished episode whole (obs, actions, rewards, terminated); `add_episode` turns it into
the n-step rows the worker's accumulator made of it (services/actor/rollout.nstep_episode: the same rows),
and `check` compares a sampled batch's rows with them column by column. A row assembled from two
senders' rows, a done or discount that does not fit where its episode ended, a reward summed over the
wrong steps: each differs from the row its stamp names, on the path worker -> fragment -> shard ring ->
sample -> learner.
"""

from __future__ import annotations

from collections import OrderedDict
from dataclasses import dataclass, field

import numpy as np

from shared.nstep import nstep_episode
from shared.protocol.stamps import STAMP_WIDTH
from shared.protocol.transitions import pack_columns, row_layout

# Rewards cross the wire as float32 in an episode and are summed in float64 on the worker: the rows agree
# to float32 rounding, not bit for bit.
RTOL, ATOL = 1e-5, 1e-6


@dataclass
class AuditResult:
    checked: int = 0  # stamped rows compared with their episode
    held: int = 0  # stamped rows of episodes not yet arrived (still running): checked when they do
    unverified: int = 0  # held rows given up (more held than max_held_rows, or their episode never came)
    unstamped: int = 0  # rows without a stamp (human demos, shards restored from disk)
    mismatches: list[str] = field(default_factory=list)  # what differed, one line per bad row
    senders: set[int] = field(default_factory=set)  # sender keys of the rows checked


class TransitionAudit:
    """The n-step rows of the last `max_episodes` episodes, by (sender key, episode id), and the sampled
    rows that wait for their episode (at most `max_held_rows`, the oldest episode's given up first)."""

    def __init__(self, obs_dim: int, act_dim: int, n_step: int, gamma: float, max_episodes: int = 20_000,
                 max_held_rows: int = 200_000):  # fmt: skip
        if max_episodes < 1 or max_held_rows < 0:
            raise ValueError(f"max_episodes >= 1 and max_held_rows >= 0, got {max_episodes}, {max_held_rows}")
        self.obs_dim, self.act_dim = int(obs_dim), int(act_dim)
        self.n_step, self.gamma, self.max_episodes = int(n_step), float(gamma), int(max_episodes)
        self.max_held_rows = int(max_held_rows)
        self._spans = row_layout(self.obs_dim, self.act_dim)
        self._rows: OrderedDict[tuple[int, int], np.ndarray] = OrderedDict()
        # Sampled rows of episodes still running: (rows [k, width], stamps [k, 3]) blocks per episode.
        self._held: OrderedDict[tuple[int, int], list[tuple[np.ndarray, np.ndarray]]] = OrderedDict()
        self.held_rows = 0

    def __len__(self) -> int:
        return len(self._rows)

    def add_episode(self, key: int, episode_id: int, obs: np.ndarray, action: np.ndarray, reward: np.ndarray,
                    terminated: bool) -> AuditResult:  # fmt: skip
        """Remember one whole episode's n-step rows (the oldest episode goes beyond max_episodes); the rows
        sampled before it arrived are checked now."""
        name = (int(key), int(episode_id))
        cols = nstep_episode(obs, action, reward, terminated, self.n_step, self.gamma)
        self._rows[name] = pack_columns(cols).block
        while len(self._rows) > self.max_episodes:
            self._rows.popitem(last=False)
        out = AuditResult()
        for rows, stamps in self._held.pop(name, []):
            self.held_rows -= len(rows)
            self._compare(rows, stamps, out)
        return out

    def check(self, rows: np.ndarray, stamps: np.ndarray) -> AuditResult:
        """Compare packed rows [n, width] with the rows their stamps [n, 3] name (one vectorised comparison
        of every row whose episode is known); rows of episodes not yet known are held for add_episode."""
        if stamps.shape != (rows.shape[0], STAMP_WIDTH):
            raise ValueError(f"stamps: shape {stamps.shape}, expected {(rows.shape[0], STAMP_WIDTH)}")
        out = AuditResult()
        stamped = stamps[:, 0] >= 0
        out.unstamped = int((~stamped).sum())
        known = np.array([(k, e) in self._rows for k, e, _ in stamps.tolist()], dtype=bool) & stamped
        self._hold(rows[stamped & ~known], stamps[stamped & ~known], out)
        self._compare(rows[known], stamps[known], out)
        return out

    def _hold(self, rows: np.ndarray, stamps: np.ndarray, out: AuditResult) -> None:
        for name in {(k, e) for k, e, _ in stamps.tolist()}:
            mine = (stamps[:, 0] == name[0]) & (stamps[:, 1] == name[1])
            self._held.setdefault(name, []).append((rows[mine].copy(), stamps[mine].copy()))
            self.held_rows += int(mine.sum())
        out.held += len(rows)
        while self.held_rows > self.max_held_rows and self._held:
            _, blocks = self._held.popitem(last=False)
            dropped = sum(len(r) for r, _ in blocks)
            self.held_rows -= dropped
            out.unverified += dropped

    def _compare(self, rows: np.ndarray, stamps: np.ndarray, out: AuditResult) -> None:
        """Rows whose episode is known against the rows their stamps name."""
        at: list[int] = []  # rows compared, and the rows they should be
        want: list[np.ndarray] = []
        for i, (key, episode, step) in enumerate(stamps.tolist()):
            expected = self._rows[(key, episode)]
            out.checked += 1
            out.senders.add(key)
            if not 0 <= step < expected.shape[0]:
                out.mismatches.append(
                    f"step {step} of sender {key:x} episode {episode}, which has {expected.shape[0]} rows"
                )
                continue
            at.append(i)
            want.append(expected[step])
        if not at:
            return
        close = np.isclose(rows[at], np.stack(want), rtol=RTOL, atol=ATOL)
        for j in np.flatnonzero(~close.all(axis=1)).tolist():
            key, episode, step = stamps[at[j]].tolist()
            bad = [k for k, (a, b) in self._spans.items() if not close[j, a:b].all()]
            out.mismatches.append(
                f"{', '.join(bad)} differ from step {step} of sender {key:x} episode {episode}"
            )
