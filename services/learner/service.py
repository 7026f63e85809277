"""Learner service: trains DDPG, TD3 or SAC (learner.algorithm) on the batches its feeder process
(feeder.py) samples from the shards, hands |TD| back to it as priorities, and serves versioned weights.
Iterations and stop rules are in progress.py, its files in checkpoint.py, what it knows of the shards
and the pool in cluster_stats.py."""

from __future__ import annotations

import collections
import random
import time
from pathlib import Path
from typing import Any

import numpy as np
import torch
import zenoh

from services.learner.algorithms.registry import make_learner
from services.learner.checkpoint import (
    VersionLease,
    learner_state,
    load_resume_state,
    nothing_to_resume,
    save_checkpoint,
    write_summary,
)
from services.learner.cluster_stats import ClusterStats
from services.learner.feed.link import EXITED, FeederDied, FeederLink
from services.learner.metrics_gate import MetricsGate, worker_id
from services.learner.obs_stats import ObsStats
from services.learner.progress import EpisodeLog, IterationLog
from services.learner.q_range import QRangeWatch, q_bound
from services.learner.tensorboard_log import ScalarLog
from services.learner.weights_server import WeightsServer
from services.learner.worker_slots import FILE_NAME as SLOTS_FILE
from services.learner.worker_slots import SlotsError, WorkerSlots
from shared.bus.liveness import LiveSet
from shared.bus.members import KnownMembers, watch_members
from shared.bus.session import blocking_publisher, new_incarnation
from shared.config import INTEGRITY_STOP, NO_SHARD_STOP, RunConfig, config_to_yaml
from shared.protocol.messages import (
    Done,
    EpisodeMetrics,
    Message,
    Progress,
    RunSpec,
    Slots,
    SlotsRequest,
    Weights,
)
from shared.protocol.transitions import PackedColumns
from shared.protocol.wire import WireError
from shared.service.base import Service, StartRefused

STATS_POLL_S = 2.0
FEED_WAIT_S = 0.001  # while training, the loop waits on the feeder's pipe this long at most (queries wait)
FEED_MESSAGES = 8  # feeder control messages handled per pass
CONTROL_POLL_S = 0.01  # while batches keep coming, the feeder's control pipe is read this often
METRICS_EVERY_UPDATES = 10  # progress.csv's losses are those of the last update that read them


class LearnerService(Service):
    TICK_EVERY_S = 0.0  # its tick keeps the sample requests in flight: every pass
    role = "learner"

    def __init__(self, cfg: RunConfig, spec: RunSpec, instance: str = "0", resume: bool = False,
                 fresh: bool = False):  # fmt: skip
        super().__init__(cfg, instance, spec)
        self.resume = resume
        # --resume finds what to resume now, before anything starts: with nothing loadable it refuses to
        # start (exit 2) rather than start afresh over the run's files, unless `fresh` allows that.
        self._found = load_resume_state(cfg.run_dir) if resume else (None, None, [])
        if resume and self._found[0] is None:
            why = nothing_to_resume(cfg.run_dir, self._found[2])
            if not fresh:
                raise StartRefused(f"{why}; pass --fresh to start this run afresh (its config.yaml, "
                                   "progress.csv and episodes.csv are rewritten)")  # fmt: skip
            self.log.warning("%s; starting afresh (--fresh)", why)
        lc = cfg.learner
        torch.set_num_threads(lc.torch_threads)
        # The feeder process starts first: its imports and session overlap with building the nets (the
        # first optimiser imports torch._dynamo, ~3 s); setup() waits for it to be ready.
        self.feeder: FeederLink | None = FeederLink(cfg, spec, f"learner-{instance}")
        try:
            self.algo = make_learner(lc.model_dump(), spec.obs_dim, spec.act_dim, seed=cfg.seed)
        except BaseException:
            self._stop_feeder()
            raise
        self.obs = ObsStats(spec.obs_dim, lc.obs_clip, lc.obs_norm, lc.obs_norm_freeze_steps)
        self.rng = random.Random(cfg.seed + 99)
        self.version = 0
        self.weights_server: WeightsServer | None = None  # setup() declares it
        # This process life's: weights versions only grow within it (a resumed learner is a new one).
        self.incarnation = new_incarnation()
        self.training = False
        self.env_steps = 0
        self.episodes = 0
        self.last_metrics: dict[str, float] = {}
        # The largest |R| / (1 - discount (1 - done)) of the rows trained on: no Q of a correct critic
        # is above it (services/learner/q_range.py); progress.csv's q_bound, and the learner warns past it.
        self.q_bound = 0.0
        self.q_watch = QRangeWatch()
        self.shards: LiveSet | None = None  # the live shards, from setup() on
        self.slots: WorkerSlots | None = None  # the run's global worker indices, from setup() on
        # Workers ever seen holding a token in this run: only their EpisodeMetrics count (issue 8).
        self.workers = KnownMembers(self.keys, "worker")
        self.metrics_gate = MetricsGate(self.workers)
        self.cluster = ClusterStats(cfg, self.keys)  # the shards' and the pool's stats, parsed strictly
        self.finished: str | None = None
        self.run_dir = cfg.run_dir
        self.iterations = IterationLog(cfg, self.run_dir / "progress.csv")
        self.episode_log = EpisodeLog(self.run_dir / "episodes.csv")
        self.scalars = ScalarLog(self.run_dir / "tensorboard", enabled=lc.tensorboard)
        self.versions = VersionLease(self.run_dir / "checkpoints" / "weights_version")
        self.resumed: dict[str, Any] | None = None
        self._elapsed0 = 0.0  # training time of earlier lives (resume)
        self.feed_counts: dict[str, int] = {}  # the feeder's counters, as it last sent them
        self._feeder_failure: str | None = None
        self._want = False
        self._ready: collections.deque[tuple[int, int, int]] = collections.deque()  # (slot, rows, shard)
        self._next_control = 0.0

    @property
    def iteration(self) -> int:
        return self.iterations.iteration

    # ---- lifecycle ---------------------------------------------------------------------------------
    def setup(self) -> None:
        self.run_dir.mkdir(parents=True, exist_ok=True)
        if self.resume and self._resume():
            self.iterations.open(resume_at=self.iteration)
            self.episode_log.open(resume_env_steps=self.env_steps)
        else:
            # Above every version an earlier learner of this run directory handed out (its lease).
            self.version = self.versions.start_after(0)
            (self.run_dir / "config.yaml").write_text(config_to_yaml(self.cfg))
            self.iterations.open()
            self.episode_log.open()
        # Global worker indices (the noise ladder's): a resumed learner keeps every block it handed out.
        slots_path = self.run_dir / SLOTS_FILE
        if not self.resume and slots_path.exists():
            slots_path.unlink()  # a fresh start: the blocks of an earlier run in this folder are not ours
        self.slots = WorkerSlots(slots_path)
        self._start_feeder()
        self.shards = LiveSet.shards(self.session, self.keys, self.cfg.replay.num_shards)
        self._shard_live_at = time.monotonic()  # stop.no_shard_s counts from here, or the last shard seen
        self.declare(self.shards)
        self.declare(watch_members(self.session, self.keys, self.workers))  # before the metrics arrive
        self.subscribe(self.keys.episode_metrics, "metrics", self.on_metrics)
        limit = self.cfg.bus.max_payload_bytes
        self.weights_server = self.declare(
            WeightsServer(self.session, self.keys.weights, self.spec, limit, self.log)
        )
        self.queryable(self.keys.worker_slots, "slots", self.on_slots)
        self.handles("stats_reply", self.on_stats_reply)  # ClusterStats.poll's queries (reply_handler)
        self.handles("feed", self.on_feed)  # what the feeder process sends (next_item)
        self.progress_pub = self.declare(blocking_publisher(self.session, self.keys.progress))
        self.done_pub = self.declare(blocking_publisher(self.session, self.keys.done))
        self._publish_weights()
        now = time.monotonic()
        self.iter_start = self._last_poll = now
        self.t0 = now - self._elapsed0  # time_s and the time budget count training time over all lives
        self._iter_updates0 = self.algo.updates
        self._iter_samples0 = self.algo.samples_trained

    def _resume(self) -> bool:
        """Load the newest learner checkpoint of the run; False when there is none."""
        path, state, refused = self._found
        self._found = (path, None, refused)  # the loaded state is not needed past this
        if path is None or state is None:
            return False
        try:
            self.algo.load_state_dict(learner_state(state))
        except (KeyError, ValueError) as e:  # e.g. a checkpoint of another algorithm or net size
            raise ValueError(f"cannot resume from {path}: {e}") from None
        self.obs.load(state["normalizer"])
        c = state["counters"]
        self.env_steps, self.episodes = int(c["env_steps"]), int(c["episodes"])
        self.iterations.load_state(state["iterations"])
        self._elapsed0 = float(c["elapsed_s"])
        self.version = self.versions.start_after(int(c["weights_version"]))
        self.rng.setstate(state["rng"]["python"])
        torch.set_rng_state(state["rng"]["torch"])
        self.resumed = {"checkpoint": str(path), "iteration": self.iteration, "updates": self.algo.updates,
                        "weights_version_from": self.version + 1, "refused": refused}  # fmt: skip
        self.log.info("resumed from %s: %s", path.name, self.resumed)
        return True

    def finish(self) -> None:
        reason = self.finished or "stopped"
        self.checkpoint("final")
        self._write_summary(reason)
        self.done_pub.put(Done(reason=reason, run_dir=str(self.run_dir)).encode())
        self.iterations.close_file()
        self.episode_log.close_file()
        self.scalars.close()

    def should_stop(self) -> bool:
        return self.finished is not None

    def close(self) -> None:
        try:
            super().close()
        finally:
            self._stop_feeder()

    # ---- the feeder process (feeder_link.py) -------------------------------------------------------
    def _start_feeder(self) -> None:
        """Wait for the feeder process started in __init__, then give it the normaliser."""
        assert self.feeder is not None  # noqa: S101 (set in __init__, cleared only by close)
        self.feeder.wait_ready()
        # Its choice of shards, seeded from the learner's RNG (a resumed one's goes on from its checkpoint).
        self._tell_feeder("seed", self.rng.getrandbits(62))
        self._send_norm()

    def _tell_feeder(self, *msg: Any) -> None:
        if self.feeder is not None:
            self._note_feeder_failure(self.feeder.send(*msg))

    def _note_feeder_failure(self, failure: str | None) -> None:
        if failure:  # a pipe broke: the feeder died (the first reason is kept)
            self._feeder_failure = self._feeder_failure or failure

    def _send_norm(self) -> None:
        self.obs.dirty = False
        norm = self.obs.norm
        self._tell_feeder("norm", norm.mean.copy(), norm.std.copy(), float(norm.clip))

    def _stop_feeder(self) -> None:
        feeder, self.feeder = self.feeder, None
        if feeder is not None:
            feeder.stop()

    def next_item(self, timeout: float) -> tuple[str, Any] | None:
        """The feeder's batches first (read here, on the training thread: no hand-over between threads
        per batch), one per pass; its control messages when no batch is waiting, or every
        CONTROL_POLL_S; then the inbox. While training, the wait is on the feeder's pipes, FEED_WAIT_S
        at most, so an inbox item waits no longer than that."""
        feeder = self.feeder
        if feeder is None:
            return self.inbox.get(timeout)
        ready = self._ready
        if not ready:
            got = feeder.batches()
            if got is None:
                self.dispatch("feed", EXITED)
            else:
                ready.extend(got)
        now = time.monotonic()
        if not ready or now >= self._next_control:
            self._next_control = now + CONTROL_POLL_S
            for msg in feeder.control(FEED_MESSAGES):
                self.dispatch("feed", msg)
        if ready:
            self.dispatch("feed", ("batch", *ready.popleft()))
            timeout = 0.0
        item = self.inbox.get(0.0)
        if item is not None or timeout <= 0.0:
            return item
        if not self._want:
            return self.inbox.get(timeout)
        feeder.wait(min(timeout, FEED_WAIT_S))
        return self.inbox.get(0.0)

    def on_feed(self, msg: tuple[Any, ...]) -> None:
        kind = msg[0]
        if kind == "batch":
            self._train(*msg[1:])
        elif kind == "counts":
            self.feed_counts = msg[1]
        elif kind == "rejected":
            self.reject("batch", WireError(msg[1], msg[2]))
        elif kind == "refused":
            self.log.warning("sample refused: %s: %s", msg[1], msg[2])
        elif kind == "fatal":
            self._feeder_failure = f"the feeder process failed:\n{msg[1]}"
        elif kind == "integrity" and not self.finished:  # a sampled row is not its episode's: a data fault
            self.finished = f"{INTEGRITY_STOP} (debug.integrity): {msg[1]}"
            self.log.error("stopping: %s", self.finished)
        elif kind == "exit" and not self._feeder_failure:
            self._feeder_failure = self.feeder.describe_exit() if self.feeder else "the feeder process exited"

    # ---- weights -----------------------------------------------------------------------------------
    def _publish_weights(self) -> None:
        self.version += 1
        self.versions.reserve(self.version)
        norm = self.obs.norm
        weights = Weights(
            incarnation=self.incarnation,
            version=self.version,
            arrays=self.algo.actor_weights(),
            obs_count=int(norm.count),
            obs_mean=norm.mean.astype(np.float64),
            obs_m2=norm.m2.astype(np.float64),
            obs_clip=norm.clip,
        ).encode()
        assert self.weights_server is not None  # noqa: S101 (declared in setup, before the first)
        self.weights_server.publish(self.incarnation, self.version, weights)

    def on_slots(self, payload: bytes, query: zenoh.Query) -> Message:
        """A worker asks for its actor's block of global worker indices (services/learner/worker_slots.py)."""
        req = self.decode(payload, SlotsRequest)
        try:
            first, count = self.slots.assign(req.actor_id, req.workers)
        except SlotsError as e:
            raise WireError("slots_request.workers", str(e)) from None
        self.counters["slots_requests"] += 1
        return Slots(first=first, count=count)

    # ---- metrics from actors -----------------------------------------------------------------------
    def on_metrics(self, payload: bytes) -> None:
        m = self.decode(payload, EpisodeMetrics)
        verdict = self.metrics_gate.offer(m, time.monotonic())
        if verdict == "count":
            self._count_metrics(m)
        elif verdict == "held":  # its token may not have arrived yet: tick() looks again
            self.counters["metrics_held"] += 1
        else:
            self._refuse_metrics(worker_id(m))

    def _refuse_metrics(self, worker: str) -> None:
        self.reject(
            "metrics_unknown_worker",
            WireError(
                "episode_metrics.actor_id", f"worker {worker[:80]!r} never held a worker token in this run"
            ),
        )

    def _check_held(self, now: float) -> None:
        """Metrics held for their worker's token: counted once it is known, refused once its grace is over."""
        ready, refused = self.metrics_gate.due(now)
        for m in ready:
            try:
                self._count_metrics(m)
            except WireError as e:  # as on_metrics would have: counted, and the learner goes on
                self.reject("metrics", e)
        for worker in refused:
            self._refuse_metrics(worker)

    def _count_metrics(self, m: EpisodeMetrics) -> None:
        if m.obs_count > 0:
            try:  # folded in (the feeder gets them at the next tick) or, off or frozen, checked and dropped
                self.obs.take(self.env_steps, m.obs_count, m.obs_mean, m.obs_m2)
            except ValueError as e:  # named by the field the check names first (mean, m2 or count)
                field = str(e).split("[", 1)[0].split(":", 1)[0].split(",", 1)[0]
                raise WireError(f"episode_metrics.obs_{field if field in ('mean', 'count') else 'm2'}",
                                str(e)) from None  # fmt: skip
        self.env_steps += m.length
        self.episodes += 1
        self.iterations.add_episode(m.episode_return, m.length, m.success)
        self.episode_log.add(time.monotonic() - self.t0, self.env_steps, m.actor_id, m.worker, m.episode_id,
                             m.episode_return, m.length, m.success, m.policy_version)  # fmt: skip

    # ---- sampling and training ---------------------------------------------------------------------
    def _ratio_ok(self) -> bool:
        cap = self.cfg.learner.max_replay_ratio
        return cap is None or self.algo.samples_trained < cap * max(self.env_steps, 1)

    @property
    def in_flight(self) -> int:
        return int(self.feed_counts.get("in_flight", 0))

    def _train(self, slot: int, rows: int, shard: int) -> None:
        """One update on the batch in `slot` (normalised and validated by the feeder); its |TD| goes back
        into the slot, and the feeder sends it to `shard` as priorities."""
        assert self.feeder is not None
        slots = self.feeder.slots
        # The feeder validated the batch (finite float32 rows of the run's layout, finite weights >= 0) and
        # only it writes the slot: no second pass here. The losses are read every few updates.
        read_metrics = not self.last_metrics or (self.algo.updates + 1) % METRICS_EVERY_UPDATES == 0
        batch = PackedColumns(slots.rows(slot, rows), self.spec.obs_dim)
        if read_metrics:  # as often as the losses are read: the bound of the rows Q is trained on
            self.q_bound = max(self.q_bound, q_bound(batch["reward"], batch["done"], batch["discount"]))
        try:
            metrics, td_abs = self.algo.update(
                batch, slots.weights(slot, rows), checked=True, metrics=read_metrics
            )
        except ValueError as e:  # e.g. negative importance weights: refused, never trained on
            self._note_feeder_failure(self.feeder.give_back(slot, done=False))
            self.reject("batch", WireError("sample_batch", str(e)))
            return
        slots.td(slot, rows)[:] = td_abs
        self._note_feeder_failure(self.feeder.give_back(slot, done=True))
        if metrics:
            self.last_metrics = metrics
        if self.algo.updates % self.cfg.learner.publish_every_updates == 0:
            self._publish_weights()

    # ---- stats of the shards and the pool (cluster_stats.py) ----------------------------------------
    def on_stats_reply(self, reply: Any) -> None:
        self.cluster.take(reply)  # a WireError is counted by the dispatch as rejected.stats_reply

    def replay_size(self) -> int:
        return self.cluster.replay_size()

    def agent_steps(self) -> int:
        """Agent env steps so far, as RLlib counts them for learning_starts: the shards' agent inserts (live,
        mid-episode) or the episodes counted, whichever is ahead (a resumed run's shards may start empty).
        Demo transitions in the zones never count, so DER on and off start training at the same point."""
        return max(self.cluster.agent_inserted(), self.env_steps)

    # ---- the loop ----------------------------------------------------------------------------------
    def tick(self) -> bool:
        now = time.monotonic()
        worked = False
        if now - self._last_poll >= STATS_POLL_S:
            self._last_poll = now
            live = self.shards.members()
            self.cluster.poll(self.session, self.inbox, live)
            self._check_shards_live(bool(live), now)
        if not self.training and self.agent_steps() >= self.cfg.learner.learning_starts:
            self.training = True
            self.log.info("learning starts: %d agent env steps (the shards last reported %d transitions, "
                          "demos included)", self.agent_steps(), self.replay_size())  # fmt: skip
        if self._feeder_failure:
            raise FeederDied(self._feeder_failure)
        if len(self.metrics_gate):
            self._check_held(now)
        if self.obs.dirty:
            self._send_norm()
        want = self.training and self._ratio_ok()
        if want != self._want:
            self._want = want
            self._tell_feeder("want", want)
        if now - self.iter_start >= self.cfg.learner.min_iter_time_s:
            self.close_iteration(now)
            worked = True
        return worked

    def _check_shards_live(self, any_live: bool, now: float) -> None:
        """stop.no_shard_s: with no shard live for that long there is nothing to train on; end the run as
        a stop rule does (checkpoint, summary, Done), saying why."""
        limit = self.cfg.stop.no_shard_s
        if any_live:
            self._shard_live_at = now
        elif limit is not None and now - self._shard_live_at > limit and not self.finished:
            self.finished = (f"{NO_SHARD_STOP} for {now - self._shard_live_at:.0f} s (stop.no_shard_s="
                             f"{limit:g}): nothing to train on")  # fmt: skip
            self.log.error("stopping: %s", self.finished)

    def close_iteration(self, now: float) -> None:
        state = {
            "time_s": now - self.t0, "dt": now - self.iter_start, "env_steps": self.env_steps,
            "episodes": self.episodes, "updates": self.algo.updates, "samples": self.algo.samples_trained,
            "updates0": self._iter_updates0, "samples0": self._iter_samples0, "metrics": self.last_metrics,
            "weights_version": self.version, "q_bound": self.q_bound,
        }  # fmt: skip
        row = self.iterations.close(state, self.cluster.shards, self.cluster.pool)
        if (warning := self.q_watch.observe(row)) is not None:
            self.log.warning("%s", warning)
        self.episode_log.flush()
        self.scalars.write(row, self.cluster.shards)
        self.progress_pub.put(Progress(row=row).encode())
        self.iter_start = now
        self._iter_updates0, self._iter_samples0 = self.algo.updates, self.algo.samples_trained
        self.checkpoint("latest")  # every iteration: a resumed learner repeats at most one
        if self.iteration % self.cfg.learner.checkpoint_every_iters == 0:
            self.checkpoint(f"iter_{self.iteration:05d}")
        reason = self.iterations.stop_reason(row, now - self.t0)
        if reason and not self.finished:
            self.finished = reason
            self.log.info("stopping: %s", self.finished)

    # ---- checkpoints and summary -------------------------------------------------------------------
    def checkpoint(self, name: str) -> Path:
        counters = {
            "iteration": self.iteration, "env_steps": self.env_steps, "episodes": self.episodes,
            "weights_version": self.version, "elapsed_s": time.monotonic() - self.t0,
        }  # fmt: skip
        extra = {
            "iterations": self.iterations.state(),
            "rng": {"python": self.rng.getstate(), "torch": torch.get_rng_state()},
        }
        return save_checkpoint(self.run_dir, name, self.algo, self.obs.norm, counters, self.cfg, extra)

    def _write_summary(self, reason: str) -> None:
        summary = {
            "run_id": self.cfg.run_id,
            "reason": reason,
            "iterations": self.iteration,
            "env_steps": self.env_steps,
            "episodes": self.episodes,
            "learner_updates": self.algo.updates,
            "samples_trained": self.algo.samples_trained,
            "final_success_rate": self.iterations.last_success,
            "best_success_rate": self.iterations.best_success,
            "success_iterations": self.iterations.counted,  # those of stop.min_episodes episodes or more
            "min_episodes": self.cfg.stop.min_episodes,
            "time_s": round(time.monotonic() - self.t0, 2),
            "algorithm": self.algo.algorithm,
            "replay_ratio": round(self.algo.samples_trained / self.env_steps, 4) if self.env_steps else None,
            "der_enabled": self.cfg.der.enabled,
            "structure": self.cfg.replay.structure,
            "pool": self.cluster.pool,
            "shards": {k: v["shard"] for k, v in sorted(self.cluster.shards.items())},
            # How far the critic's mean Q went past the range the rewards allow (services/learner/q_range.py).
            "q_range": {
                "bound": self.q_bound,
                "excursions": self.q_watch.excursions,
                "largest_abs_mean_q_outside": self.q_watch.largest,
            },
            "checkpoint": str(self.run_dir / "checkpoints" / "final.pt"),
            "counters": {**self.feed_counts, **self.counters},
        }
        write_summary(self.run_dir, summary)

    def stats(self) -> dict[str, Any]:
        data = {
            **self.feed_counts,
            **super().stats(),
            "iteration": self.iteration,
            "worker_slots": self.slots.stats() if self.slots is not None else None,
            "updates": self.algo.updates,
            "env_steps": self.env_steps,
            "weights_version": self.version,
            "training": self.training,
            "in_flight": self.in_flight,
            "resumed": self.resumed,
            "rejected_liveliness": (self.shards.rejected if self.shards is not None else 0)
            + self.workers.rejected,
            "weights_incarnation": self.incarnation,
            "workers": self.workers.stats(),
            "metrics_held_now": len(self.metrics_gate),
            **self.obs.stats(),
        }
        counts = self.weights_server.counts() if self.weights_server is not None else {}
        for name, n in counts.items():  # its own thread's
            data[name] = data.get(name, 0) + n
        return data
