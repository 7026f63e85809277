"""One prioritized replay shard with a demonstration zone (DER paper, Sec. III); pure numpy, no transport.

Slot layout: C slots [0, C) are reserved for the demonstration zone, the agent ring is [C, capacity).
C = max(demo_capacity, human demo transitions + episode_room) (zone_plan), the same with DER on and off,
so both arms get the same agent ring (issue 10); demos that cannot fit are refused, never dropped.
- DER off: the zone is exactly the preloaded human demos, kept for good (the rest of the C slots stay
  empty).
- DER on: the zone is the C slots, a FIFO over transitions. Human demos enter first, with room for a
  pool episode of episode_room after them; pool episodes (add_demo_episode) then evict the oldest zone
  transitions. With protect_human_demos the human demos are pinned at the front of the zone and the
  FIFO runs over the remaining slots; without it they are simply the oldest and go first (the paper's
  behaviour).
Every written slot gets the current max priority (the authors' code left stale priorities on refreshed
demo slots, see FACTS.md) and a fresh uid, so a priority update for an overwritten slot is ignored.
"""

from __future__ import annotations

import json
from typing import Any

import numpy as np

from services.replay.compiled import all_finite
from services.replay.sumtree import SumTree
from services.replay.zone import zone_plan
from shared.compiled import jit
from shared.protocol.stamps import NO_STAMP, STAMP_WIDTH
from shared.protocol.transitions import (
    COLUMNS,
    SOURCE_AGENT,
    SOURCE_HUMAN,
    SOURCE_NAMES,
    SOURCE_POOL,
    PackedColumns,
    column_shapes,
    concat_columns,
    row_width,
)

EMPTY_UID = -1


def _rows_slice(columns: dict[str, np.ndarray], start: int, stop: int) -> dict[str, np.ndarray]:
    """Rows start:stop of a column dict (packed rows stay packed)."""
    if isinstance(columns, PackedColumns):
        return PackedColumns(columns.block[start:stop], columns.obs_dim)
    return {k: v[start:stop] for k, v in columns.items()}


SOURCES = (SOURCE_AGENT, SOURCE_HUMAN, SOURCE_POOL)
DEMO_PRIORITIES = ("td", "top", "bonus")  # what a zone row's priority is after an update (update_priorities)


@jit
def _copy_into_ring(
    rows, uid, source, base, ring, ptr, buf, offsets, counts, first_uid, src
):  # pragma: no cover - compiled
    """Block k (counts[k] float32 rows at byte offsets[k] of buf) into slots base + (ptr + i) % ring, the
    blocks one after another, each slot with uid first_uid + i and `src`; returns how many of the slots
    were empty before."""
    width = rows.shape[1]
    slot, i, empty = ptr, 0, 0
    for k in range(offsets.size):
        data = buf[offsets[k] : offsets[k] + 4 * width * counts[k]].view(np.float32)
        for r in range(counts[k]):
            at = base + slot
            dst = rows[at]
            for j in range(width):
                dst[j] = data[r * width + j]
            if uid[at] == EMPTY_UID:
                empty += 1
            uid[at] = first_uid + i
            source[at] = src
            i += 1
            slot += 1
            if slot == ring:
                slot = 0
    return empty


class ReplayShard:
    """Proportional prioritized replay (Schaul et al. 2016) over agent data plus a demonstration zone."""

    def __init__(
        self,
        *,
        capacity: int,
        obs_dim: int,
        act_dim: int,
        demo_capacity: int,
        der_enabled: bool,
        episode_room: int = 0,
        alpha: float = 0.5,
        beta: float = 0.4,
        eps: float = 1e-6,
        protect_human_demos: bool = False,
        demo_priority: str = "td",
        demo_bonus: float = 1.0,
        seed: int | None = None,
        stamped: bool = False,
    ) -> None:
        _check_int("capacity", capacity, low=2)
        _check_int("obs_dim", obs_dim, low=1)
        _check_int("act_dim", act_dim, low=1)
        # The least the zone reserves (zone_plan): with DER on at least one slot, the FIFO's.
        _check_int("demo_capacity", demo_capacity, low=1 if der_enabled else 0, high=capacity // 2)
        _check_int("episode_room", episode_room, low=0, high=capacity // 2)
        if not (np.isfinite(alpha) and alpha >= 0):
            raise ValueError(f"alpha must be finite and >= 0, got {alpha!r}")
        if demo_priority not in DEMO_PRIORITIES:
            raise ValueError(
                f"demo_priority must be one of {', '.join(DEMO_PRIORITIES)}, got {demo_priority!r}"
            )
        if not (np.isfinite(demo_bonus) and demo_bonus >= 0):
            raise ValueError(f"demo_bonus must be finite and >= 0, got {demo_bonus!r}")
        if not (np.isfinite(eps) and eps > 0):
            raise ValueError(f"eps must be finite and > 0 (keeps every stored row sampleable), got {eps!r}")
        self.capacity = int(capacity)
        self.obs_dim, self.act_dim = int(obs_dim), int(act_dim)
        self.der_enabled = bool(der_enabled)
        # Without DER the demos are permanent anyway, so protection only matters (and is only kept) with DER.
        self.protect_human_demos = bool(protect_human_demos) and self.der_enabled
        self.alpha, self.eps = float(alpha), float(eps)
        self.demo_priority, self.demo_bonus = demo_priority, float(demo_bonus)
        self.set_beta(beta)
        self.rng = np.random.default_rng(seed)
        self.max_priority = 1.0

        self._shapes = column_shapes(self.obs_dim, self.act_dim)
        # One float32 row per slot, the six columns side by side (shared.protocol.transitions: packed rows),
        # so a fragment is stored with one copy and a batch gathered with one take; _data holds column views.
        # Touched now, not at the first write into each page: with transparent huge pages a first write
        # zeroes 2 MB, and while the ring filled, a shard's insert path spent 23% of its time in those
        # page faults (perf, bench/bench_wire.py). The ring's memory is resident from the start.
        self._rows = np.empty((self.capacity, row_width(self.obs_dim, self.act_dim)), dtype=np.float32)
        self._rows.fill(0.0)
        self._data = dict(PackedColumns(self._rows, self.obs_dim))
        self.source = np.full(self.capacity, SOURCE_AGENT, dtype=np.uint8)
        self.uid = np.full(self.capacity, EMPTY_UID, dtype=np.int64)
        # debug.integrity: the stamp of each slot's row (shared/protocol/stamps.py), written with it, sampled
        # with it.
        self.stamps = np.full((self.capacity, STAMP_WIDTH), NO_STAMP, dtype=np.int64) if stamped else None
        self._tree = SumTree(self.capacity)
        self._next_uid = 0
        self._size = 0

        # The layout with no human demos; load_human_demos sets it for the demos it loads (zone_plan).
        self.demo_capacity, self.episode_room = int(demo_capacity), int(episode_room)
        self._ring_base = max(self.demo_capacity, self.episode_room)
        self._zone_capacity = self._ring_base if self.der_enabled else 0
        self._zone_pinned = 0
        self._zone_ptr = 0
        self._agent_ptr = 0
        self._demos_loaded = False
        self.refreshes = 0
        self.inserted = {name: 0 for name in SOURCE_NAMES.values()}
        # Transitions handed out in samples, by source: how much of training the demo zone makes up.
        self._sampled = np.zeros(len(SOURCE_NAMES), dtype=np.int64)

    # ----------------------------------------------------------------------------------------- writing
    @classmethod
    def for_run(
        cls, cfg: Any, obs_dim: int, act_dim: int, shard_id: int, seed: int | None = None
    ) -> ReplayShard:
        """Shard ``shard_id`` of a run config (shared.config.RunConfig): capacity, zone and PER settings.

        The seed defaults to the one the replay service uses (cfg.seed * 1000 + 17 + shard_id). The zone
        reserves at least demo_capacity(cfg) slots, and room for one whole episode after the human demos.
        """
        from shared.spec import demo_capacity, env_dims

        r = cfg.replay
        return cls(
            capacity=r.shard_capacity, obs_dim=obs_dim, act_dim=act_dim, demo_capacity=demo_capacity(cfg),
            episode_room=env_dims(cfg.env)[2], der_enabled=cfg.der.enabled, alpha=r.alpha, beta=r.beta,
            eps=r.eps, protect_human_demos=r.protect_human_demos, demo_priority=r.demo_priority,
            demo_bonus=r.demo_priority_bonus,
            seed=cfg.seed * 1000 + 17 + shard_id if seed is None else seed, stamped=cfg.debug.integrity,
        )  # fmt: skip

    def load_human_demos(self, episodes: list[dict[str, np.ndarray]]) -> None:
        """Preload human demonstration episodes (already n-step) into the zone; once, before any add.

        Every episode is kept: the zone is sized for them (zone_plan), or a ValueError naming the sizes
        refuses them all, and the shard is unchanged.
        """
        if self._demos_loaded or self._size:
            raise ValueError("load_human_demos must be called once, before any other data is added")
        checked = [self._check_columns(ep, f"human demo episode {i}") for i, ep in enumerate(episodes)]
        for i, (_, n) in enumerate(checked):
            if n == 0:
                raise ValueError(f"human demo episode {i} has no transitions")
        self._zone_capacity, self._ring_base = zone_plan(
            [n for _, n in checked], capacity=self.capacity, demo_capacity=self.demo_capacity,
            episode_room=self.episode_room, der_enabled=self.der_enabled, protect=self.protect_human_demos,
        )  # fmt: skip
        self._demos_loaded = True
        if not checked:
            return
        columns = concat_columns([c for c, _ in checked])
        n = sum(n for _, n in checked)
        slots = np.arange(n, dtype=np.int64)
        self._write(slots, columns, SOURCE_HUMAN)
        if self.der_enabled and self.protect_human_demos:
            self._zone_pinned = n
        elif self.der_enabled:
            self._zone_ptr = n % self._zone_capacity

    def add(
        self, columns: dict[str, np.ndarray], checked: bool = False, stamps: np.ndarray | None = None
    ) -> None:
        """Agent transitions into the agent ring, overwriting the oldest; new rows get max priority.

        `checked`: the columns are those of a message already validated against this shard's shapes
        (shared.protocol.messages.check_columns: the six keys, float32, the row shapes, all finite), so they
        are not checked again. `stamps`: the rows' stamps (a stamped shard keeps them; None: not stamped)."""
        if checked:
            n = int(columns["reward"].shape[0])
        else:
            columns, n = self._check_columns(columns, "add")
        self._demos_loaded = True  # the zone size is fixed from now on
        ring, ptr = self.agent_capacity, self._agent_ptr
        if n > ring:  # earlier rows would be overwritten by later ones within this very call: only the
            skip = n - ring  # last `ring` rows are written, each where one add per row would leave it
            columns = _rows_slice(columns, skip, n)
            stamps = None if stamps is None else stamps[skip:]
            self.inserted["agent"] += skip
            ptr, n = (ptr + skip) % ring, ring
        self._write_ring(self._ring_base, ring, ptr, n, columns, SOURCE_AGENT, stamps)
        self._agent_ptr = (ptr + n) % ring

    def add_rows(self, blocks: list[np.ndarray], stamps: list[np.ndarray | None] | None = None) -> None:
        """`add` of several packed-row blocks in order (a shard's burst of fragments), as one write: one
        copy into the ring (two at its wrap), one priority fill. Each block is (rows, row width) float32,
        finite: a validated fragment's rows (shared.protocol.fast_codecs.decode_fragment), not checked again.
        `stamps`: per block its stamps or None (kept by a stamped shard)."""
        if not blocks:
            return
        block = blocks[0] if len(blocks) == 1 else np.concatenate(blocks)
        joined = None
        if self.stamps is not None and stamps is not None and any(st is not None for st in stamps):
            joined = np.concatenate([
                np.full((len(b), STAMP_WIDTH), NO_STAMP, np.int64) if st is None else st
                for b, st in zip(blocks, stamps, strict=True)
            ])  # fmt: skip
        self.add(PackedColumns(block, self.obs_dim), checked=True, stamps=joined)

    def add_from_buffer(self, buf: np.ndarray, offsets: list[int], counts: list[int]) -> None:
        """`add_rows` of blocks that lie in one byte buffer (a shard's joined burst, services/replay/
        ingest.py): block k is counts[k] rows of float32 at byte offsets[k] of the uint8 array `buf`, any
        alignment, validated and not checked again. One compiled pass copies them into the ring: numpy's
        copies release the GIL, which the Zenoh callback thread then takes, and the shard waits for it."""
        n = sum(counts)
        if n == 0:
            return
        ring, ptr = self.agent_capacity, self._agent_ptr
        # A stamped shard (debug.integrity) writes its slots' stamps too: the plain path, unstamped rows.
        if n > ring or self.stamps is not None:  # later rows overwrite earlier ones: add's rule decides
            self.add_rows([self.rows_in(buf, o, c) for o, c in zip(offsets, counts, strict=True)])
            return
        self._demos_loaded = True  # the zone size is fixed from now on
        base = self._ring_base
        self._size += _copy_into_ring(
            self._rows, self.uid, self.source, base, ring, ptr, buf, np.asarray(offsets, np.int64),
            np.asarray(counts, np.int64), self._next_uid, SOURCE_AGENT,
        )  # fmt: skip
        self._next_uid += n
        first, value = min(n, ring - ptr), self.max_priority**self.alpha
        self._tree._fill(base + ptr, base + ptr + first, value)
        if first < n:
            self._tree._fill(base, base + n - first, value)
        self.inserted["agent"] += n
        self._agent_ptr = (ptr + n) % ring

    def rows_in(self, buf: np.ndarray, offset: int, count: int) -> np.ndarray:
        """A (count, row width) float32 view of the rows at byte `offset` of the uint8 array `buf`."""
        width = self._rows.shape[1]
        return buf[offset : offset + 4 * width * count].view(np.float32).reshape(count, width)

    def add_demo_episode(
        self, columns: dict[str, np.ndarray], source: int = SOURCE_POOL, stamps: np.ndarray | None = None
    ) -> None:
        """One whole demo episode (DER refresh) into the zone FIFO, evicting its oldest unpinned rows."""
        if not self.der_enabled:
            raise ValueError("add_demo_episode needs der_enabled=True (without DER the zone is fixed)")
        if source not in SOURCE_NAMES:
            raise ValueError(f"source must be one of {sorted(SOURCE_NAMES)}, got {source!r}")
        columns, n = self._check_columns(columns, "add_demo_episode")
        writable = self._zone_capacity - self._zone_pinned
        if n == 0:
            raise ValueError("add_demo_episode: the episode has no transitions")
        if n > writable:
            raise ValueError(
                f"demo episode has {n} transitions, more than the {writable} writable zone slots "
                f"(zone {self._zone_capacity}, pinned {self._zone_pinned})"
            )
        self._demos_loaded = True
        self._write_ring(self._zone_pinned, writable, self._zone_ptr, n, columns, int(source), stamps)
        self._zone_ptr = (self._zone_ptr + n) % writable
        self.refreshes += 1

    def _write_ring(self, base: int, length: int, ptr: int, n: int, columns: dict[str, np.ndarray],
                    source: int, stamps: np.ndarray | None = None) -> None:  # fmt: skip
        """Rows into ring slots base + (ptr + i) % length, i < n <= length: one or two slice writes."""
        first = min(n, length - ptr)
        if first == n:
            self._write(slice(base + ptr, base + ptr + n), columns, source, stamps)
        else:
            head, tail = (None, None) if stamps is None else (stamps[:first], stamps[first:n])
            self._write(slice(base + ptr, base + length), _rows_slice(columns, 0, first), source, head)
            self._write(slice(base, base + n - first), _rows_slice(columns, first, n), source, tail)

    def _write(self, slots: np.ndarray | slice, columns: dict[str, np.ndarray], source: int,
               stamps: np.ndarray | None = None) -> None:  # fmt: skip
        """Store rows at slots (an index array, or a slice for a contiguous run: plain copies)."""
        if isinstance(columns, PackedColumns) and columns.obs_dim == self.obs_dim:
            self._rows[slots] = columns.block  # the same row layout: one copy
        else:
            for k in COLUMNS:
                self._data[k][slots] = columns[k]
        if self.stamps is not None:  # an overwritten slot never keeps its old row's stamp
            self.stamps[slots] = NO_STAMP if stamps is None else stamps
        self._write_meta(slots, source)

    def _write_meta(self, slots: np.ndarray | slice, source: int) -> None:
        """The rest of a write once the rows are in: size, source, fresh uids, max priority."""
        run = isinstance(slots, slice)
        n = slots.stop - slots.start if run else slots.size
        if self._size < self.capacity:  # a full shard stays full: no slot is ever emptied
            self._size += int(np.count_nonzero(self.uid[slots] == EMPTY_UID))
        self.source[slots] = source
        self.uid[slots] = np.arange(self._next_uid, self._next_uid + n, dtype=np.int64)
        self._next_uid += n
        if run:
            self._tree._fill(slots.start, slots.stop, self.max_priority**self.alpha)
        else:
            self._tree.update(slots, np.full(n, self.max_priority**self.alpha))
        self.inserted[SOURCE_NAMES[source]] += n

    def _check_columns(self, columns: dict[str, np.ndarray], what: str) -> tuple[dict[str, np.ndarray], int]:
        missing = [k for k in COLUMNS if k not in columns]
        if missing:
            raise ValueError(f"{what}: missing columns {missing}")
        n = int(np.shape(columns["reward"])[0]) if np.ndim(columns["reward"]) else -1
        out = {}
        for k in COLUMNS:
            v = np.asarray(columns[k], dtype=np.float32)
            expected = (n, *self._shapes[k])
            if v.shape != expected:
                self._raise_non_finite(out, what)  # an earlier column's NaN is named first
                raise ValueError(f"{what}: column {k!r} has shape {v.shape}, expected {expected}")
            out[k] = v
        # One compiled pass over all columns (numpy's isfinite().all() costs ~3 us per column).
        if not all_finite(tuple(out.values())):
            self._raise_non_finite(out, what)
        if isinstance(columns, PackedColumns) and columns.block.dtype == np.float32:
            return columns, n  # its views passed as they are: keep the block for a one-copy write
        return out, n

    @staticmethod
    def _raise_non_finite(columns: dict[str, np.ndarray], what: str) -> None:
        for k, v in columns.items():
            if not np.isfinite(v).all():
                raise ValueError(f"{what}: column {k!r} holds NaN or inf")

    # ---------------------------------------------------------------------------------------- sampling
    def sample(self, batch_size: int, rng: np.random.Generator | None = None) -> dict[str, np.ndarray]:
        """Proportional stratified sample: one uniform draw in each of batch_size equal segments of the total.

        weights are the IS weights (N * P(i))**-beta divided by the largest weight any stored transition
        could get (that of the minimum priority), so all weights are <= 1.
        """
        columns, extra = self.sample_packed(batch_size, rng)
        return {**columns, **extra}

    def sample_packed(
        self, batch_size: int, rng: np.random.Generator | None = None
    ) -> tuple[PackedColumns, dict[str, np.ndarray]]:
        """`sample`, as (the columns as packed rows, {indices, uids, weights, source, probabilities})."""
        _check_int("batch_size", batch_size, low=1)
        if self._size == 0:
            raise ValueError("cannot sample from an empty replay shard")
        rng = self.rng if rng is None else rng
        # Prefix i = (i + u_i) * total / batch_size; weight (N P(i))^-b / (N P_min)^-b = (leaf / leaf_min)^-b.
        idx, probabilities, weights = self._tree._sample(rng.random(batch_size), self.beta)
        # One take(axis=0) of whole rows: a 512-row batch is one gather of 512 rows (faster than fancy
        # indexing, and than one take per column).
        columns = PackedColumns(self._rows.take(idx, axis=0), self.obs_dim)
        extra = {
            "indices": idx, "uids": self.uid.take(idx), "weights": weights, "source": self.source.take(idx),
            "probabilities": probabilities,
        }  # fmt: skip
        if self.stamps is not None:
            extra["stamps"] = self.stamps.take(idx, axis=0)
        self._sampled += np.bincount(extra["source"], minlength=len(SOURCE_NAMES))[: len(SOURCE_NAMES)]
        return columns, extra

    def update_priorities(self, indices: np.ndarray, uids: np.ndarray, priorities: np.ndarray) -> int:
        """Set priorities (|TD error|) where the slot still holds the sampled transition; returns count."""
        idx = np.asarray(indices, dtype=np.int64).reshape(-1)
        uid = np.asarray(uids, dtype=np.int64).reshape(-1)
        prio = np.asarray(priorities, dtype=np.float64).reshape(-1)
        if not (idx.size == uid.size == prio.size):
            raise ValueError(
                f"update_priorities: {idx.size} indices, {uid.size} uids, {prio.size} priorities"
            )
        if idx.size == 0:
            return 0
        if self.demo_priority != "td":
            prio = self._demo_priorities(idx, prio)
        # One compiled pass: validate, keep the live rows (uid still there), set (p + eps) ** alpha.
        status, applied, pmax = self._tree._update_live(self.uid, idx, uid, prio, self.eps, self.alpha)
        if status == 1:
            raise ValueError(f"update_priorities: indices must lie in [0, {self.capacity})")
        if status == 2:
            if not np.isfinite(prio).all():
                raise ValueError("update_priorities: priorities hold NaN or inf")
            raise ValueError(f"update_priorities: priorities must be >= 0, got {prio.min()}")
        if applied:
            self.max_priority = max(self.max_priority, pmax)
        return applied

    def _demo_priorities(self, idx: np.ndarray, prio: np.ndarray) -> np.ndarray:
        """The priorities with the zone's rows (human and pool demos) raised: `bonus` adds demo_bonus to
        their |TD| (DDPGfD's epsilon_D), `top` sets them to the highest priority the shard has seen, this
        update's included (the paper keeps demos "with top priorities"). Checked first, as the compiled
        pass would, so a bad update is refused before anything is changed."""
        if idx.min() < 0 or idx.max() >= self.capacity:
            raise ValueError(f"update_priorities: indices must lie in [0, {self.capacity})")
        if not np.isfinite(prio).all():
            raise ValueError("update_priorities: priorities hold NaN or inf")
        if prio.min() < 0:
            raise ValueError(f"update_priorities: priorities must be >= 0, got {prio.min()}")
        demo = self.source[idx] != SOURCE_AGENT
        if not demo.any():
            return prio
        prio = prio.copy()
        if self.demo_priority == "bonus":
            prio[demo] += self.demo_bonus
        else:
            agent = prio[~demo]
            prio[demo] = max(self.max_priority, float(agent.max()) if agent.size else 0.0)
        return prio

    def set_beta(self, beta: float) -> None:
        """Set the IS exponent (for annealing towards 1)."""
        if not (np.isfinite(beta) and 0 <= beta <= 1):
            raise ValueError(f"beta must lie in [0, 1], got {beta!r}")
        self.beta = float(beta)

    # ------------------------------------------------------------------------------------------- state
    @property
    def size(self) -> int:
        """Occupied slots."""
        return self._size

    @property
    def agent_capacity(self) -> int:
        """Slots of the agent ring (the same with DER on and off)."""
        return self.capacity - self._ring_base

    def stats(self) -> dict:
        """Sizes, zone occupancy by source, insert totals, refreshes and max priority."""
        zone_uid = self.uid[: self._zone_capacity]
        zone_src = self.source[: self._zone_capacity][zone_uid != EMPTY_UID]
        counts = np.bincount(zone_src, minlength=3)
        zone_size = int(zone_src.size)
        return {
            "size": self._size,
            "capacity": self.capacity,
            "agent_size": self._size - zone_size,
            "agent_capacity": self.agent_capacity,
            "zone_size": zone_size,
            "zone_capacity": self._zone_capacity,
            "zone_pinned": self._zone_pinned,
            "zone_by_source": {SOURCE_NAMES[s]: int(counts[s]) for s in SOURCES},
            "inserted": dict(self.inserted),
            "inserted_total": sum(self.inserted.values()),
            "refreshes": self.refreshes,
            "max_priority": self.max_priority,
            "sampled_by_source": self.sampled_by_source(),
        }

    def sampled_by_source(self) -> dict[str, int]:
        """Transitions handed out in samples so far (a transition drawn twice counts twice), by source."""
        return {SOURCE_NAMES[s]: int(self._sampled[s]) for s in SOURCES}

    # ------------------------------------------------------------------------------------ checkpoints
    STATE_FORMAT = 1

    def state_dict(self) -> tuple[dict[str, Any], dict[str, np.ndarray]]:
        """(meta, arrays) of the whole state, as copies: only occupied slots are stored (with their slot,
        uid, source and leaf priority), so a part-filled shard checkpoints small. Inverse: load_state_dict.
        """
        live = np.flatnonzero(self.uid != EMPTY_UID)
        arrays = {f"col.{k}": self._data[k][live] for k in COLUMNS}
        arrays.update(
            slots=live, uid=self.uid[live], source=self.source[live], priority=self._tree.values(live).copy()
        )
        meta = {
            "format": self.STATE_FORMAT,
            **self._identity(),
            "beta": self.beta,
            "max_priority": self.max_priority,
            "next_uid": int(self._next_uid),
            "zone_capacity": self._zone_capacity,
            "ring_base": self._ring_base,
            "zone_pinned": self._zone_pinned,
            "zone_ptr": self._zone_ptr,
            "agent_ptr": self._agent_ptr,
            "demos_loaded": self._demos_loaded,
            "refreshes": self.refreshes,
            "inserted": dict(self.inserted),
            "sampled": self.sampled_by_source(),
            # PCG64's state holds 128-bit integers, which msgpack cannot: keep it as JSON text.
            "rng": json.dumps(self.rng.bit_generator.state),
        }
        return meta, arrays

    def _identity(self) -> dict[str, Any]:
        return {
            "capacity": self.capacity, "obs_dim": self.obs_dim, "act_dim": self.act_dim,
            "der_enabled": self.der_enabled, "protect_human_demos": self.protect_human_demos,
            "alpha": self.alpha, "eps": self.eps,
        }  # fmt: skip

    def load_state_dict(self, meta: dict[str, Any], arrays: dict[str, np.ndarray]) -> None:
        """Restore a state_dict into this fresh shard; ValueError naming the field if it does not fit."""
        if self._size or self._demos_loaded:
            raise ValueError("load_state_dict needs a fresh shard (nothing loaded or added yet)")
        if meta.get("format") != self.STATE_FORMAT:
            raise ValueError(
                f"shard state format {meta.get('format')!r}, this build reads {self.STATE_FORMAT}"
            )
        for key, mine in self._identity().items():
            if meta.get(key) != mine:
                raise ValueError(
                    f"shard state has {key}={meta.get(key)!r}, this shard is configured with {mine!r}"
                )
        slots = np.asarray(arrays["slots"], dtype=np.int64)
        n = slots.size
        if n and (slots.min() < 0 or slots.max() >= self.capacity or np.unique(slots).size != n):
            raise ValueError(f"shard state: slots must be distinct and lie in [0, {self.capacity})")
        for k, shape in self._shapes.items():
            a = arrays[f"col.{k}"]
            if a.shape != (n, *shape) or a.dtype != np.float32:
                raise ValueError(
                    f"shard state: column {k!r} is {a.dtype}{a.shape}, expected float32{(n, *shape)}"
                )
        for k, dtype in (("uid", np.int64), ("source", np.uint8), ("priority", np.float64)):
            if arrays[k].shape != (n,) or arrays[k].dtype != dtype:
                raise ValueError(
                    f"shard state: {k} is {arrays[k].dtype}{arrays[k].shape}, expected {n} {dtype}"
                )
        zone = int(meta["zone_capacity"])
        base = int(meta.get("ring_base", zone))  # states written before the agent ring had its own base
        if not 0 <= zone <= base <= self.capacity // 2 or not 0 <= int(meta["zone_pinned"]) <= zone:
            raise ValueError(
                f"shard state: zone_capacity {zone} / ring_base {base} / zone_pinned {meta['zone_pinned']} "
                f"out of range"
            )
        sampled = meta.get("sampled", {})  # absent in states of older builds: counted from 0 again
        counts = [int(sampled.get(SOURCE_NAMES[s], 0)) if isinstance(sampled, dict) else 0 for s in SOURCES]
        if min(counts) < 0:
            raise ValueError(f"shard state: sampled counts {counts} must be >= 0")
        for k in COLUMNS:
            self._data[k][slots] = arrays[f"col.{k}"]
        self.uid[slots] = arrays["uid"]
        self.source[slots] = arrays["source"]
        self._tree.update(slots, arrays["priority"])
        self._size = n
        self.set_beta(float(meta["beta"]))
        self.max_priority = float(meta["max_priority"])
        self._next_uid = int(meta["next_uid"])
        self._zone_capacity, self._ring_base = zone, base
        self._zone_pinned = int(meta["zone_pinned"])
        self._zone_ptr = int(meta["zone_ptr"])
        self._agent_ptr = int(meta["agent_ptr"])
        self._demos_loaded = bool(meta["demos_loaded"])
        self.refreshes = int(meta["refreshes"])
        self.inserted = {name: int(meta["inserted"].get(name, 0)) for name in SOURCE_NAMES.values()}
        self._sampled = np.array(counts, dtype=np.int64)
        self.rng.bit_generator.state = json.loads(meta["rng"])

    def priority_sum(self) -> float:
        """Sum of all leaf priorities (p^alpha): what proportional sampling normalises by."""
        return self._tree.total()


def warm_up() -> float:
    """Compile (or load from numba's on-disk cache) every compiled path a shard uses; returns seconds.

    A shard service calls it before it declares itself alive: with an empty cache the first add, sample
    and update would otherwise take several seconds each while actors wait for acks and resend.
    """
    import time

    from services.replay.ingest import warm_up_parser
    from shared.protocol.transitions import empty_columns, pack_columns

    t0 = time.perf_counter()
    warm_up_parser()
    shard = ReplayShard(capacity=64, obs_dim=2, act_dim=1, demo_capacity=8, der_enabled=True, seed=0)
    cols = empty_columns(2, 1, 4)
    shard.load_human_demos([cols])
    shard.add(cols)
    block = pack_columns(cols).block
    shard.add_from_buffer(np.frombuffer(block.tobytes(), np.uint8), [0], [block.shape[0]])
    shard.add_demo_episode(cols)
    batch = shard.sample(4)
    shard.update_priorities(batch["indices"], batch["uids"], np.ones(4, dtype=np.float32))
    fresh = ReplayShard(capacity=64, obs_dim=2, act_dim=1, demo_capacity=8, der_enabled=True, seed=0)
    fresh.load_state_dict(*shard.state_dict())
    return time.perf_counter() - t0


def _check_int(name: str, value: object, *, low: int, high: int | None = None) -> None:
    if isinstance(value, bool) or not isinstance(value, (int, np.integer)):
        raise ValueError(f"{name} must be an integer, got {value!r}")
    if value < low or (high is not None and value > high):
        limit = f">= {low}" if high is None else f"in [{low}, {high}]"
        raise ValueError(f"{name} must be {limit}, got {value}")
