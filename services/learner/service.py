"""Learner service: samples shards with several queries in flight, trains DDPG, sends priorities,
serves versioned weights, closes iterations (progress.csv), checkpoints, and decides when to stop."""

from __future__ import annotations

import csv
import json
import random
import time
from pathlib import Path
from typing import Any

import numpy as np
import torch
import zenoh

from services.learner.ddpg import DDPG, DDPGConfig
from shared.bus import LiveSet, blocking_publisher, payload_bytes
from shared.config import RunConfig, config_to_yaml
from shared.messages import (
    Done,
    EpisodeMetrics,
    Message,
    NotModified,
    PriorityUpdate,
    Progress,
    RunSpec,
    SampleBatch,
    SampleRequest,
    Stats,
    StatsRequest,
    Weights,
    WeightsRequest,
    decode_message,
)
from shared.normalize import RunningMeanStd
from shared.service import Service
from shared.wire import WireError

STATS_POLL_S = 2.0


def progress_columns(num_shards: int) -> list[str]:
    cols = [
        "iteration", "time_s", "env_steps", "episodes", "episodes_this_iter", "success_rate",
        "episode_reward_mean", "episode_len_mean", "learner_updates", "samples_trained", "samples_per_s",
        "updates_per_s", "critic_loss", "actor_loss", "mean_q", "weights_version", "pool_episodes",
        "pool_transitions", "zone_human_total", "zone_pool_total",
    ]  # fmt: skip
    for k in range(num_shards):
        cols += [f"shard{k}_size", f"shard{k}_zone_human", f"shard{k}_zone_pool", f"shard{k}_zone_agent"]
    return cols


class LearnerService(Service):
    role = "learner"

    def __init__(self, cfg: RunConfig, spec: RunSpec, instance: str = "0"):
        super().__init__(cfg, instance, spec)
        lc = cfg.learner
        torch.set_num_threads(lc.torch_threads)
        self.ddpg = DDPG(
            spec.obs_dim,
            spec.act_dim,
            DDPGConfig(
                hidden=tuple(lc.hidden),
                actor_lr=lc.actor_lr,
                critic_lr=lc.critic_lr,
                actor_loss_coeff=lc.actor_loss_coeff,
                critic_loss_coeff=lc.critic_loss_coeff,
                huber_delta=lc.huber_delta,
                target_update_samples=lc.target_update_samples,
                l2_reg=lc.l2_reg,
            ),
            seed=cfg.seed,
        )
        self.norm = RunningMeanStd(spec.obs_dim, clip=lc.obs_clip)
        self.rng = random.Random(cfg.seed + 99)
        self.version = 0
        self.weights_bytes = b""
        self.in_flight = 0
        self.training = False
        self.env_steps = 0
        self.episodes = 0
        self.iteration = 0
        self.window: list[tuple[float, int, bool]] = []
        self.last_metrics: dict[str, float] = {}
        self.shard_stats: dict[int, dict[str, Any]] = {}
        self.pool_stats: dict[str, Any] = {}
        self.best_success = 0.0
        self.last_success = 0.0
        self.finished: str | None = None
        self.run_dir = cfg.run_dir
        self._prio_pubs: dict[int, Any] = {}
        self._csv_file: Any = None
        self._csv: Any = None

    # ---- lifecycle ---------------------------------------------------------------------------------
    def setup(self) -> None:
        self.run_dir.mkdir(parents=True, exist_ok=True)
        (self.run_dir / "config.yaml").write_text(config_to_yaml(self.cfg))
        self._csv_file = open(self.run_dir / "progress.csv", "w", newline="")  # noqa: SIM115 - closed in finish
        self._csv = csv.DictWriter(self._csv_file, fieldnames=progress_columns(self.cfg.replay.num_shards))
        self._csv.writeheader()
        self.shards = LiveSet(self.session, self.keys, "replay")
        self.declare(self.shards)
        self.subscribe(self.keys.episode_metrics, "metrics")
        self.queryable(self.keys.weights, "weights")
        self.progress_pub = self.declare(blocking_publisher(self.session, self.keys.progress))
        self.done_pub = self.declare(blocking_publisher(self.session, self.keys.done))
        self._publish_weights()
        now = time.monotonic()
        self.t0 = self.iter_start = self._last_poll = now
        self._iter_updates0 = 0
        self._iter_samples0 = 0

    def finish(self) -> None:
        reason = self.finished or "stopped"
        self.checkpoint(final=True)
        self._write_summary(reason)
        self.done_pub.put(Done(reason=reason, run_dir=str(self.run_dir)).encode())
        if self._csv_file is not None:
            self._csv_file.close()

    def should_stop(self) -> bool:
        return self.finished is not None

    # ---- weights -----------------------------------------------------------------------------------
    def _publish_weights(self) -> None:
        self.version += 1
        self.weights_bytes = Weights(
            version=self.version,
            arrays=self.ddpg.actor_weights(),
            obs_count=int(self.norm.count),
            obs_mean=self.norm.mean.astype(np.float64),
            obs_m2=self.norm.m2.astype(np.float64),
            obs_clip=self.norm.clip,
        ).encode()

    def on_weights(self, payload: bytes, query: zenoh.Query) -> Message | bytes:
        req = self.decode(payload, WeightsRequest)
        self.counters["weights_requests"] += 1
        if req.have_version >= self.version:
            return NotModified(version=self.version)
        return self.weights_bytes

    # ---- metrics from actors -----------------------------------------------------------------------
    def on_metrics(self, payload: bytes) -> None:
        m = self.decode(payload, EpisodeMetrics)
        if m.obs_count > 0:
            try:
                self.norm.merge(m.obs_count, m.obs_mean, m.obs_m2)
            except ValueError as e:
                raise WireError("episode_metrics.obs_m2", str(e)) from None
        self.env_steps += m.length
        self.episodes += 1
        self.window.append((m.episode_return, m.length, m.success))

    # ---- sampling and training ---------------------------------------------------------------------
    def _ratio_ok(self) -> bool:
        cap = self.cfg.learner.max_replay_ratio
        return cap is None or self.ddpg.samples_trained < cap * max(self.env_steps, 1)

    def _request_batch(self) -> bool:
        live = self.shards.members()
        if not live:
            return False
        shard = int(self.rng.choice(live))
        inbox = self.inbox
        self.session.get(
            self.keys.shard_sample(shard),
            handler=zenoh.handlers.Callback(
                lambda r: inbox.put("batch", r), lambda: inbox.put("batch_done", None, control=True)
            ),
            payload=SampleRequest(batch_size=self.cfg.learner.train_batch_size).encode(),
            timeout=5.0,
        )
        self.in_flight += 1
        return True

    def on_batch_done(self, _: Any) -> None:
        self.in_flight -= 1

    def on_batch(self, reply: Any) -> None:
        msg = self.reply_message(reply, SampleBatch, "sample")
        if msg is None:
            return
        cols = dict(msg.columns)
        cols["obs"] = self.norm.normalize(cols["obs"])
        cols["next_obs"] = self.norm.normalize(cols["next_obs"])
        metrics, td_abs = self.ddpg.update(cols, msg.weights)
        self.last_metrics = metrics
        self._send_priorities(msg.shard_id, msg.indices, msg.uids, td_abs)
        if self.ddpg.updates % self.cfg.learner.publish_every_updates == 0:
            self._publish_weights()

    def _send_priorities(self, shard: int, indices: np.ndarray, uids: np.ndarray, td: np.ndarray) -> None:
        pub = self._prio_pubs.get(shard)
        if pub is None:
            pub = self._prio_pubs[shard] = self.declare(
                blocking_publisher(self.session, self.keys.shard_priorities(shard))
            )
        pub.put(PriorityUpdate(shard_id=shard, indices=indices, uids=uids, priorities=td).encode())

    # ---- stats polling -----------------------------------------------------------------------------
    def _poll_stats(self) -> None:
        inbox = self.inbox
        req = StatsRequest().encode()
        for shard in self.shards.members():
            self.session.get(
                self.keys.stats("replay", shard), handler=lambda r: inbox.put("stats_reply", r), payload=req,
                timeout=2.0,
            )  # fmt: skip
        self.session.get(
            self.keys.stats("pool", "0"),
            handler=lambda r: inbox.put("stats_reply", r),
            payload=req,
            timeout=2.0,
        )

    def on_stats_reply(self, reply: Any) -> None:
        if reply.ok is None:
            return
        msg = decode_message(payload_bytes(reply.ok), (Stats,), None, self.cfg.bus.max_payload_bytes)
        if msg.role == "replay":
            self.shard_stats[int(msg.instance)] = msg.data
        elif msg.role == "pool":
            self.pool_stats = msg.data

    def replay_size(self) -> int:
        return sum(int(s.get("shard", {}).get("size", 0)) for s in self.shard_stats.values())

    # ---- the loop ----------------------------------------------------------------------------------
    def tick(self) -> bool:
        now = time.monotonic()
        worked = False
        if now - self._last_poll >= STATS_POLL_S:
            self._last_poll = now
            self._poll_stats()
        if not self.training and self.replay_size() >= self.cfg.learner.learning_starts:
            self.training = True
            self.log.info("learning starts: %d transitions in replay", self.replay_size())
        if self.training:
            while self.in_flight < self.cfg.learner.requests_in_flight and self._ratio_ok():
                if not self._request_batch():
                    break
                worked = True
        if now - self.iter_start >= self.cfg.learner.min_iter_time_s:
            self.close_iteration(now)
            worked = True
        return worked

    def close_iteration(self, now: float) -> None:
        self.iteration += 1
        dt = max(now - self.iter_start, 1e-9)
        returns = [w[0] for w in self.window]
        successes = [w[2] for w in self.window]
        success_rate = float(np.mean(successes)) if successes else 0.0
        row: dict[str, Any] = {
            "iteration": self.iteration,
            "time_s": round(now - self.t0, 3),
            "env_steps": self.env_steps,
            "episodes": self.episodes,
            "episodes_this_iter": len(self.window),
            "success_rate": round(success_rate, 4),
            "episode_reward_mean": round(float(np.mean(returns)), 4) if returns else "",
            "episode_len_mean": round(float(np.mean([w[1] for w in self.window])), 2) if self.window else "",
            "learner_updates": self.ddpg.updates,
            "samples_trained": self.ddpg.samples_trained,
            "samples_per_s": round((self.ddpg.samples_trained - self._iter_samples0) / dt, 1),
            "updates_per_s": round((self.ddpg.updates - self._iter_updates0) / dt, 2),
            "critic_loss": round(self.last_metrics.get("critic_loss", float("nan")), 6),
            "actor_loss": round(self.last_metrics.get("actor_loss", float("nan")), 6),
            "mean_q": round(self.last_metrics.get("mean_q", float("nan")), 4),
            "weights_version": self.version,
            "pool_episodes": self.pool_stats.get("episodes", 0),
            "pool_transitions": self.pool_stats.get("transitions", 0),
        }
        human = pool = 0
        for k in range(self.cfg.replay.num_shards):
            shard = self.shard_stats.get(k, {}).get("shard", {})
            zone = shard.get("zone_by_source", {})
            row[f"shard{k}_size"] = shard.get("size", 0)
            row[f"shard{k}_zone_human"] = zone.get("human_demo", 0)
            row[f"shard{k}_zone_pool"] = zone.get("pool_demo", 0)
            row[f"shard{k}_zone_agent"] = zone.get("agent", 0)
            human += zone.get("human_demo", 0)
            pool += zone.get("pool_demo", 0)
        row["zone_human_total"], row["zone_pool_total"] = human, pool
        self._csv.writerow(row)
        self._csv_file.flush()
        self.progress_pub.put(Progress(row=row).encode())
        self.last_success = success_rate
        if len(self.window) >= self.cfg.stop.min_episodes:
            self.best_success = max(self.best_success, success_rate)
        self.window = []
        self.iter_start = now
        self._iter_updates0, self._iter_samples0 = self.ddpg.updates, self.ddpg.samples_trained
        if self.iteration % self.cfg.learner.checkpoint_every_iters == 0:
            self.checkpoint()
        self._check_stop(row, now)

    def _check_stop(self, row: dict[str, Any], now: float) -> None:
        st = self.cfg.stop
        enough = row["episodes_this_iter"] >= st.min_episodes
        if st.success_rate is not None and enough and row["success_rate"] >= st.success_rate:
            self.finished = f"success_rate {row['success_rate']:.3f} >= {st.success_rate}"
        if self.finished is None and st.iterations is not None and self.iteration >= st.iterations:
            self.finished = f"reached {st.iterations} iterations"
        if self.finished is None and st.time_s is not None and now - self.t0 >= st.time_s:
            self.finished = f"time budget {st.time_s:g} s spent"
        if self.finished:
            self.log.info("stopping: %s", self.finished)

    # ---- checkpoints and summary -------------------------------------------------------------------
    def checkpoint(self, final: bool = False) -> Path:
        ckpt_dir = self.run_dir / "checkpoints"
        ckpt_dir.mkdir(parents=True, exist_ok=True)
        state = {
            "ddpg": self.ddpg.state_dict(),
            "normalizer": self.norm.to_dict(),
            "counters": {
                "iteration": self.iteration,
                "env_steps": self.env_steps,
                "episodes": self.episodes,
                "weights_version": self.version,
            },
            "config": self.cfg.model_dump(mode="json"),
        }
        path = ckpt_dir / ("final.pt" if final else f"iter_{self.iteration:05d}.pt")
        tmp = path.with_suffix(".tmp")
        torch.save(state, tmp)
        tmp.replace(path)  # atomic: a crash never leaves a half-written checkpoint
        return path

    def _write_summary(self, reason: str) -> None:
        summary = {
            "run_id": self.cfg.run_id,
            "reason": reason,
            "iterations": self.iteration,
            "env_steps": self.env_steps,
            "episodes": self.episodes,
            "learner_updates": self.ddpg.updates,
            "samples_trained": self.ddpg.samples_trained,
            "final_success_rate": self.last_success,
            "best_success_rate": self.best_success,
            "time_s": round(time.monotonic() - self.t0, 2),
            "der_enabled": self.cfg.der.enabled,
            "structure": self.cfg.replay.structure,
            "pool": self.pool_stats,
            "shards": {k: v.get("shard", {}) for k, v in sorted(self.shard_stats.items())},
            "checkpoint": str(self.run_dir / "checkpoints" / "final.pt"),
            "counters": dict(self.counters),
        }
        (self.run_dir / "summary.json").write_text(json.dumps(summary, indent=2, default=str))

    def stats(self) -> dict[str, Any]:
        return {
            **super().stats(),
            "iteration": self.iteration,
            "updates": self.ddpg.updates,
            "env_steps": self.env_steps,
            "weights_version": self.version,
            "training": self.training,
            "in_flight": self.in_flight,
        }
