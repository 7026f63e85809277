"""One actor worker: its own env, seed, Zenoh session, policy copy and acknowledged sender.

Runs in a spawned process (or a thread for in-process tests). Fragments of `sample_batch_size`
n-step transitions go to a random live shard; whole successful episodes go to the pool; weights
and normaliser are pulled by version within the learner incarnation the worker follows
(weights_follower.py). The random warm-up and the weights' pull interval are the worker's share of
the actor's `exploration_steps` and `weight_sync_steps` (rollout.per_worker_steps).
"""

from __future__ import annotations

import json
import logging
import multiprocessing as mp
import os
import random
import threading
import time
import zlib
from collections import Counter
from typing import Any

import numpy as np
import zenoh

from services.actor.noise_ladder import ladder_noise_scale
from services.actor.rollout import (
    FragmentBuffer,
    GaussianNoise,
    OUNoise,
    per_worker_steps,
    weights_due,
)
from services.actor.weights_follower import Offer, WeightsFollower
from shared.bus.delivery import AckedSender
from shared.bus.liveness import LiveSet
from shared.bus.session import blocking_publisher, open_session, payload_bytes
from shared.config import RunConfig
from shared.envs import make_env
from shared.envs.success import SuccessRule
from shared.normalize import ObsStatsAccumulator, RunningMeanStd
from shared.nstep import NStepAccumulator
from shared.numpy_policy import Layers, NumpyPolicy
from shared.protocol.fast_codecs import encode_fragment
from shared.protocol.keys import Keys
from shared.protocol.messages import (
    EpisodeMetrics,
    EpisodeRecord,
    ErrorReply,
    ExperienceFragment,
    NotModified,
    Slots,
    SlotsRequest,
    Stats,
    Weights,
    WeightsRequest,
    decode_message,
)
from shared.protocol.stamps import episode_stamps, sender_key
from shared.protocol.transitions import RowChunks, num_rows
from shared.protocol.wire import WireError
from shared.service.resources import resident_mib
from shared.spec import env_info, run_spec

RATE_CONTROLLED_UNACKED = 2  # messages in flight per worker when the shards hold a replay ratio


def worker_seed(cfg: RunConfig, actor_id: str, worker_index: int) -> int:
    return (cfg.seed * 1_000_003 + zlib.crc32(actor_id.encode()) * 1009 + worker_index) % (2**31 - 1)


class Pacer:
    """Keeps a loop at or below `rate` iterations per second (None: no limit)."""

    def __init__(self, rate: float | None):
        self.period = 1.0 / rate if rate else 0.0
        self.next_t = time.monotonic()

    def wait(self, stop: threading.Event) -> None:
        if not self.period:
            return
        now = time.monotonic()
        ahead = self.next_t - now
        if ahead > 0.002:
            stop.wait(ahead)
        # Never bank more than a second of credit after a stall.
        self.next_t = max(self.next_t, now - 1.0) + self.period


class ActorWorker:
    """The env loop of one worker; `run(stop)` until stopped, then flush and close."""

    def __init__(self, cfg: RunConfig, actor_id: str, worker_index: int, in_process: bool = False,
                 parent_pid: int | None = None, shares_process: bool | None = None,
                 process_workers: int = 1):  # fmt: skip
        self.cfg = cfg
        self.actor_id = actor_id
        self.worker_index = worker_index
        self.sender_id = f"{actor_id}.w{worker_index}"
        self.in_process = in_process  # in a worker process (watches its actor) rather than the actor's
        # A thread beside other Python threads (the actor's services, or its worker process's siblings).
        self.shares_process = (not in_process) if shares_process is None else shares_process
        self.process_workers = process_workers  # workers in its process (actor.envs_per_process)
        # The actor's pid as the actor gave it: read here, getppid() would already be 1 (init) when the
        # actor died while this process was still starting, and the orphan would never notice.
        self._parent_pid = os.getppid() if parent_pid is None else parent_pid
        self.log = logging.getLogger(f"der.actor.{self.sender_id}")
        self.keys = Keys(cfg.run_id)
        self.spec = run_spec(cfg)
        # The policy acts in [-1, 1]; the env gets its own units (shared/actions.py).
        self.actions = env_info(cfg.env).actions
        self.seed = worker_seed(cfg, actor_id, worker_index)
        self.rng = random.Random(self.seed)
        self.np_rng = np.random.default_rng(self.seed)
        a = cfg.actor
        # Ape-X's noise ladder over every worker of the run (services/actor/noise_ladder.py): the position
        # of its global index, once the learner gave its actor's block; its index within the actor until
        # then (the same for the first actor of a run, whose block starts at 0).
        self.global_index: int | None = None
        self._slot_replies: list[bytes] = []  # filled on Zenoh's thread, read by the env loop
        self._slots_asked_at = -1e9
        scale = ladder_noise_scale(a.noise_scale, worker_index)
        self.noise = (
            OUNoise(self.spec.act_dim, theta=a.ou_theta, sigma=a.ou_sigma, scale=scale, rng=self.np_rng)
            if a.noise_type == "ou"
            else GaussianNoise(self.spec.act_dim, scale=scale, rng=self.np_rng)
        )
        # DDPG and TD3 workers add noise to a deterministic policy; SAC's sample their Gaussian policy.
        self.sampled = cfg.learner.algorithm == "sac"
        # The actor net in numpy: the worker's process never imports torch (shared/numpy_policy.py).
        self.policy = NumpyPolicy(cfg.learner.algorithm, self.spec.obs_dim, self.spec.act_dim,
                                  tuple(cfg.learner.hidden))  # fmt: skip
        self.norm = RunningMeanStd(self.spec.obs_dim, clip=cfg.learner.obs_clip)
        # Shares of actor-wide budgets: N workers explore and lag, in env steps, as one worker would.
        self.exploration_steps = per_worker_steps(a.exploration_steps, a.workers)
        self.sync_every = per_worker_steps(a.weight_sync_steps, a.workers, least=1)
        self.version = -1
        self.follower = WeightsFollower()  # which learner incarnation's weights it takes
        self.steps = 0
        self.episodes = 0
        self.successes = 0
        self._last_sync_step = -(10**9)
        self._last_sync_t = time.monotonic()
        self._weights_at: float | None = None  # when the weights it acts with were taken
        self.counters: Counter[str] = Counter()  # replies refused, weights taken (its stats query)
        self.audit_pub: Any = None  # debug.integrity's publisher of whole episodes (set in run)
        self._started = time.monotonic()

    def _orphaned(self) -> bool:
        """True when the actor service died without stopping us (kill -9): never live on as an orphan."""
        if not self.in_process:
            return False
        # Forked by a forkserver (actor.start_method), a worker's parent is that server, not the actor:
        # multiprocessing's parent sentinel, a pipe the actor holds open, says whether the actor lives.
        parent = mp.parent_process()
        if parent is not None and parent.pid == self._parent_pid:
            if parent.is_alive():
                return False
        elif os.getppid() == self._parent_pid:
            return False
        self.log.warning("actor service %d is gone; worker %d stops", self._parent_pid, self.worker_index)
        return True

    def stats(self) -> dict[str, Any]:
        taken = self._weights_at
        return {
            **self.counters, **self.follower.counters, **self.sender.counts, "steps": self.steps,
            "episodes": self.episodes, "weights_version": self.version,
            "weights_incarnation": self.follower.incarnation, "rejected_liveliness": self.shards.rejected,
            "uptime_s": round(time.monotonic() - self._started, 3),
            # Seconds since the weights it acts with were taken (None before its first).
            "weights_age_s": None if taken is None else round(time.monotonic() - taken, 2),
            "global_index": self.global_index, "noise_scale": self.noise.scale,
            # Its process's resident memory (thread workers: the actor's), shared by process_workers.
            "rss_mib": resident_mib(), "process_workers": self.process_workers,
        }  # fmt: skip

    def _on_stats(self, query: Any) -> None:
        """A stats query, answered on Zenoh's thread: it only copies a few counters (never blocks)."""
        try:
            query.reply(  # on its own key: a poll of every service at once tells its replies apart by it
                self.keys.stats("worker", self.sender_id),
                Stats(role="worker", instance=self.sender_id, data=self.stats()).encode(),
            )
        except Exception as e:  # a failed reply must not take Zenoh's thread down
            self.log.debug("stats reply failed: %s", e)

    # ---- transport helpers -------------------------------------------------------------------------
    def _pick_shard(self) -> str | None:
        live = self.shards.members()
        return self.keys.shard_insert(int(self.rng.choice(live))) if live else None

    def _resend_key(self, key: str) -> str | None:
        """Where a fragment goes again: the same shard while it is alive (its de-duplication then stores
        it once), another live one only when it has gone (a fragment moved to a second shard while the
        first still holds it would be stored twice); None while no shard is live (held, AckedSender)."""
        live = self.shards.members()
        if any(self.keys.shard_insert(int(m)) == key for m in live):  # members are valid shard indices
            return key
        return self._pick_shard()

    def _pool_resend_key(self, key: str) -> str | None:
        """An episode goes again to the pool while one is live; none is (a partition): it is held."""
        return key if self.pools.members() else None

    # ---- worker slots: its global index ------------------------------------------------------------------
    SLOTS_ASK_EVERY_S = 2.0

    def _poll_slots(self) -> None:
        """Take the learner's answer when one came (checked: a Slots for this actor's worker count), else ask
        again every SLOTS_ASK_EVERY_S. Never waits: the reply arrives on Zenoh's thread."""
        workers = self.cfg.actor.workers
        while self._slot_replies:
            try:
                msg = decode_message(self._slot_replies.pop(), (Slots, ErrorReply), spec=self.spec)
                if isinstance(msg, ErrorReply):
                    raise WireError(f"slots ({msg.field})", f"the learner refused: {msg.reason[:200]}")
                assert isinstance(msg, Slots)
                if msg.count != workers:
                    raise WireError("slots.count", f"{msg.count}: this actor runs {workers} workers")
            except WireError as e:
                self.counters["rejected.slots"] += 1
                if self.counters["rejected.slots"] <= 5:
                    self.log.warning("refused a worker-slots reply: %s", e)
                continue
            self._slot_replies.clear()
            self._take_index(msg.first + self.worker_index)
            return
        now = time.monotonic()
        if now - self._slots_asked_at < self.SLOTS_ASK_EVERY_S:
            return
        self._slots_asked_at = now
        request = SlotsRequest(actor_id=self.actor_id, workers=workers).encode()
        every_reply = zenoh.QueryConsolidation(zenoh.ConsolidationMode.NONE)
        self.session.get(
            self.keys.worker_slots, handler=self._on_slots_reply, payload=request, timeout=2.0,
            target=zenoh.QueryTarget.ALL, consolidation=every_reply,
        )  # fmt: skip

    def _on_slots_reply(self, reply: Any) -> None:
        if reply.ok is not None and len(self._slot_replies) < 8:  # bounded, whatever peers answer
            self._slot_replies.append(payload_bytes(reply.ok))

    def _take_index(self, g: int) -> None:
        self.global_index = g
        self.noise.scale = ladder_noise_scale(self.cfg.actor.noise_scale, g)
        self.log.info("worker %d of the run (the learner's slots): noise scale %.4g", g, self.noise.scale)

    def _sync_weights(self) -> None:
        """Ask for weights; every reply is checked whole before anything changes (a bad one leaves the
        policy, the normaliser and the version as they were), then WeightsFollower picks which to take."""
        self._last_sync_step = self.steps
        self._last_sync_t = time.monotonic()
        have_incarnation, have_version = self.follower.request()
        request = WeightsRequest(have_version=have_version, have_incarnation=have_incarnation)
        # Every reply, not one per key: a peer answering on the learner's key must not hide the learner's.
        replies = self.session.get(
            self.keys.weights, payload=request.encode(), timeout=2.0, target=zenoh.QueryTarget.ALL,
            consolidation=zenoh.QueryConsolidation(zenoh.ConsolidationMode.NONE),
        )  # fmt: skip
        offers: list[Offer] = []
        # What each reply the follower might take loads (at most two are kept, however many came).
        loads: dict[str, tuple[Offer, RunningMeanStd, Layers]] = {}
        kept: dict[str, Offer] = {}
        for reply in replies:
            if reply.ok is None:
                continue
            try:
                msg = decode_message(
                    payload_bytes(reply.ok),
                    (Weights, NotModified, ErrorReply),
                    self.spec,
                    self.cfg.bus.max_payload_bytes,
                )
                if isinstance(msg, NotModified):
                    offers.append(Offer(msg.incarnation, msg.version, full=False))
                elif isinstance(msg, Weights):
                    norm = RunningMeanStd.from_dict(
                        {"dim": self.spec.obs_dim, "clip": msg.obs_clip, "count": msg.obs_count,
                         "mean": msg.obs_mean, "m2": msg.obs_m2}
                    )  # fmt: skip
                    layers = self.policy.checked(dict(msg.arrays))
                    offer = Offer(msg.incarnation, msg.version)
                    offers.append(offer)
                    slot = self.follower.keep(offer, kept)
                    if slot is not None:
                        loads[slot] = (offer, norm, layers)
            except ValueError as e:  # WireError is a ValueError
                self.counters["rejected.weights"] += 1
                if self.counters["rejected.weights"] <= 20:
                    self.log.warning("ignored a bad weights reply: %s", e)
        switches = self.follower.counters["weights_incarnation_switches"]
        chosen = self.follower.sync(offers)
        if chosen is None:
            return
        _, norm, layers = next(v for v in loads.values() if v[0] is chosen)
        self.policy.load(layers)
        self.norm, self.version = norm, chosen.version
        self._weights_at = time.monotonic()
        self.counters["weights_taken"] += 1
        if chosen.incarnation != have_incarnation:
            switched = self.follower.counters["weights_incarnation_switches"] != switches
            self.log.log(logging.WARNING if switched else logging.INFO,
                         "following learner incarnation %s from version %d", chosen.incarnation,
                         chosen.version)  # fmt: skip

    def _act(self, obs: np.ndarray) -> np.ndarray:
        if self.steps < self.exploration_steps or self.version < 0:
            return self.np_rng.uniform(-1.0, 1.0, self.spec.act_dim).astype(np.float32)
        x = self.norm.normalize(obs)
        if self.sampled:  # a = tanh(mu + sigma * eps), eps from the worker's own seeded generator
            mu, log_std = self.policy.dist(x)
            u = mu + np.exp(log_std) * self.np_rng.standard_normal(self.spec.act_dim)
            return np.tanh(u).astype(np.float32)
        a = self.policy.act(x)
        return np.clip(a + self.noise.sample(), -1.0, 1.0).astype(np.float32)

    def _encode_fragment(self, seq: int, cols: dict[str, np.ndarray], stamps: np.ndarray | None) -> bytes:
        if stamps is None:
            return encode_fragment(
                self.sender_id, self.sender.incarnation, seq, self.worker_index, self.version, cols
            )
        return ExperienceFragment(
            sender=self.sender_id, incarnation=self.sender.incarnation, seq=seq, worker=self.worker_index,
            policy_version=self.version, columns=cols, stamps=stamps,
        ).encode()  # fmt: skip

    def _send_fragment(self, cols: dict[str, np.ndarray], stop: threading.Event,
                       stamps: np.ndarray | None = None) -> None:  # fmt: skip
        self.sender.wait_capacity(stop)
        key = self._pick_shard()
        while key is None and not stop.is_set() and not self._orphaned():  # no shard: wait for one
            stop.wait(0.05)
            key = self._pick_shard()
        if key is None:
            return
        seq = self.sender.next_seq()
        self.sender.send(seq, self._encode_fragment(seq, cols, stamps), key, rekey=self._resend_key)

    def _end_episode(self, ep: dict[str, list], terminated: bool, truncated: bool, success: bool,
                     obs_stats: ObsStatsAccumulator, ep_seed: int) -> None:  # fmt: skip
        self.episodes += 1
        ret = float(np.sum(ep["reward"]))
        count, mean, m2 = obs_stats.take()
        self.metrics_pub.put(
            EpisodeMetrics(
                actor_id=self.actor_id, worker=self.worker_index, episode_id=self.episodes,
                episode_return=ret,
                length=len(ep["reward"]), success=success, policy_version=self.version, obs_count=count,
                obs_mean=np.asarray(mean, np.float64), obs_m2=np.asarray(m2, np.float64),
            ).encode()
        )  # fmt: skip
        if not (success or self.audit_pub is not None):
            return
        rec = EpisodeRecord(
            sender=self.sender_id, incarnation=self.sender.incarnation, seq=0, actor_id=self.actor_id,
            worker=self.worker_index,
            episode_id=self.episodes, policy_version=self.version, seed=ep_seed,
            obs=np.asarray(ep["obs"], np.float32), action=np.asarray(ep["action"], np.float32),
            reward=np.asarray(ep["reward"], np.float32), terminated=terminated, truncated=truncated,
            success=success,
        )  # fmt: skip
        if self.audit_pub is not None:  # debug.integrity: the learner checks sampled rows against it
            self.audit_pub.put(rec.encode())
        if success:
            self.successes += 1
            seq = self.sender.next_seq()
            self.sender.send(seq, rec.model_copy(update={"seq": seq}).encode(), self.keys.pool_episodes,
                             rekey=self._pool_resend_key)  # fmt: skip

    # ---- the loop ----------------------------------------------------------------------------------
    def run(self, stop: threading.Event) -> None:
        env = make_env(self.cfg.env.id, **self.cfg.env.kwargs)
        self.session = open_session(self.cfg.bus, "actor", self.cfg.run_id)
        a = self.cfg.actor
        # Under rate control (learner.replay_ratio) a deferred fragment must hold the worker back at once:
        # with the usual window it could run max_unacked fragments (3,200 steps at the defaults) ahead of
        # what the shards took, and the ratio per env step would sag by that much.
        self.max_unacked = (
            a.max_unacked
            if self.cfg.samples_per_insert is None
            else min(a.max_unacked, RATE_CONTROLLED_UNACKED)
        )
        self.sender = AckedSender(
            self.session, self.sender_id, self.keys, a.ack_timeout_s, self.max_unacked, a.max_attempts
        )
        self.shards = LiveSet.shards(self.session, self.keys, self.cfg.replay.num_shards)
        self.pools = LiveSet(self.session, self.keys, "pool")
        self.metrics_pub = blocking_publisher(self.session, self.keys.episode_metrics)
        # debug.integrity: rows stamped (sender, episode, step), every episode sent whole to the learner.
        audit = self.cfg.debug.integrity
        self.audit_pub = blocking_publisher(self.session, self.keys.debug_episodes) if audit else None
        stamp_key = sender_key(self.sender_id, self.sender.incarnation)
        stamp_chunks = RowChunks(a.sample_batch_size) if audit else None  # cut as `frags` cuts rows
        ep_rows = 0  # rows of the episode emitted so far: the step of the next one
        stats_q = self.session.declare_queryable(self.keys.stats("worker", self.sender_id), self._on_stats)
        token = self.session.liveliness().declare_token(self.keys.alive("worker", self.sender_id))
        nstep = NStepAccumulator(a.n_step, a.gamma, self.spec.obs_dim, self.spec.act_dim)
        frags = FragmentBuffer(a.sample_batch_size)
        rule = SuccessRule.for_env(self.cfg.env)
        obs_stats = ObsStatsAccumulator(self.spec.obs_dim)
        self.log.info(
            "worker %d started (incarnation %s, seed %d, %s)", self.worker_index,
            self.sender.incarnation, self.seed,
            "actions sampled from the SAC policy" if self.sampled else f"noise scale {self.noise.scale:.4g}",
        )  # fmt: skip
        try:
            while not stop.is_set() and not self.shards.members() and not self._orphaned():
                self._poll_slots()
                stop.wait(0.05)
            ep_seed = self.seed * 7919 + self.episodes
            obs, _ = env.reset(seed=ep_seed)
            ep: dict[str, list] = {"obs": [obs], "action": [], "reward": []}
            rule.reset()
            self.noise.reset()
            pace = Pacer(a.max_steps_per_s)
            while not stop.is_set():
                pace.wait(stop)
                if self.steps % 200 == 0 and self._orphaned():
                    break
                if self.global_index is None and self.steps % 50 == 0:
                    self._poll_slots()
                if weights_due(self.steps - self._last_sync_step, time.monotonic() - self._last_sync_t,
                               self.sync_every, a.weight_sync_s):  # fmt: skip
                    self._sync_weights()
                action = self._act(np.asarray(obs, np.float32))
                next_obs, reward, terminated, truncated, info = env.step(self.actions.to_env(action))
                self.steps += 1
                rule.update(reward, terminated, truncated, info)
                ep["obs"].append(next_obs)
                ep["action"].append(action)
                ep["reward"].append(reward)
                new_rows = nstep.push(obs, action, reward, next_obs, terminated, truncated)
                ready = frags.add(new_rows)
                if stamp_chunks is None:
                    for frag in ready:
                        self._send_fragment(frag, stop)
                else:
                    n = num_rows(new_rows)
                    chunks = stamp_chunks.add(episode_stamps(stamp_key, self.episodes + 1, ep_rows, n))
                    ep_rows += n
                    for frag, stamps in zip(ready, chunks, strict=True):
                        self._send_fragment(frag, stop, stamps)
                obs = next_obs
                if terminated or truncated:
                    obs_stats.add(np.asarray(ep["obs"], np.float64))
                    self._end_episode(
                        ep, bool(terminated), bool(truncated), rule.success(), obs_stats, ep_seed
                    )
                    ep_seed = self.seed * 7919 + self.episodes
                    obs, _ = env.reset(seed=ep_seed)
                    ep = {"obs": [obs], "action": [], "reward": []}
                    ep_rows = 0
                    rule.reset()
                    self.noise.reset()
                self.sender.poll()
                if self.shares_process:
                    # A worker in a thread (in-process runs and tests, a process of several workers)
                    # hands the GIL on once a step: its numpy policy never releases it, and without this
                    # the other threads would wait out Python's 5 ms switch interval after each of its.
                    time.sleep(0)
            rest = frags.flush()
            rest_stamps = stamp_chunks.flush() if stamp_chunks is not None else None
            live_key = self._pick_shard()
            # At shutdown never wait for capacity: the shards may be stopping too.
            if rest is not None and live_key is not None and self.sender.in_flight < self.max_unacked:
                seq = self.sender.next_seq()
                self.sender.send(seq, self._encode_fragment(seq, rest, rest_stamps), live_key)
            if not self.sender.flush(timeout_s=1.5):
                self.log.warning("%d messages unacknowledged at shutdown", self.sender.in_flight)
            self.log.info("worker %d stopped (incarnation %s): %d steps, %d episodes, %s",
                          self.worker_index, self.sender.incarnation, self.steps, self.episodes,
                          json.dumps(self.sender.counts))  # fmt: skip
        finally:
            token.undeclare()
            stats_q.undeclare()
            self.metrics_pub.undeclare()
            if self.audit_pub is not None:
                self.audit_pub.undeclare()
            self.shards.close()
            self.pools.close()
            self.sender.close()
            self.session.close()
            env.close()


def worker_process_main(cfg_json: str, actor_id: str, worker_indices: list[int], stop: Any, log_level: str,
                        parent_pid: int | None = None) -> None:  # fmt: skip
    """Entry point of a worker process: one worker, or several in threads (actor.envs_per_process)."""
    import signal
    import sys

    from shared.service.cli import setup_logging

    setup_logging(log_level)
    signal.signal(signal.SIGINT, signal.SIG_IGN)  # the parent decides; it sets `stop`
    # A SIGTERM stops this process's workers alone, cleanly: its stop flag's set() is one store.
    signal.signal(signal.SIGTERM, lambda *_: stop.set())
    cfg = RunConfig.model_validate_json(cfg_json)
    # Workers are paced and the learner is the bottleneck: on a host they share, they yield the CPU to it.
    # 30 workers at nice 0 took two thirds of 2 cores and left the learner 29 updates/s (23 trained
    # samples per env step, against about 100 with 2 workers); at nice 19 it kept 110 (issue 33).
    if cfg.actor.nice:
        os.nice(cfg.actor.nice)
    if len(worker_indices) == 1:
        ActorWorker(cfg, actor_id, worker_indices[0], in_process=True, parent_pid=parent_pid).run(stop)
        return
    sys.exit(run_worker_group(cfg, actor_id, worker_indices, stop, parent_pid))


def run_worker_group(cfg: RunConfig, actor_id: str, worker_indices: list[int], stop: Any,
                     parent_pid: int | None) -> int:  # fmt: skip
    """Several workers in threads of this process until `stop`; 0 when every one stopped because asked.
    One that ends on its own (an error, its actor gone) stops the others and the process exits 1, so the
    actor restarts the group whole rather than running on with a worker missing."""
    log = logging.getLogger(f"der.actor.{actor_id}.group")
    failed: list[int] = []

    def one(i: int) -> None:
        try:
            ActorWorker(cfg, actor_id, i, in_process=True, parent_pid=parent_pid, shares_process=True,
                        process_workers=len(worker_indices)).run(stop)  # fmt: skip
        except BaseException:
            log.exception("worker %d failed", i)
            failed.append(i)
        else:
            if not stop.is_set():
                failed.append(i)
        finally:
            if failed:
                stop.set()

    threads = [
        threading.Thread(target=one, args=(i,), name=f"worker-{i}", daemon=True) for i in worker_indices
    ]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    if failed:
        log.warning("worker(s) %s ended on their own; the process's other workers stopped with them", failed)
    return 1 if failed else 0


__all__ = ["ActorWorker", "run_worker_group", "worker_process_main"]
