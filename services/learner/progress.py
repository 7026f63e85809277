"""The learner's iterations: episode results of the current one, progress.csv rows, the stop rules.

Pure Python/numpy (no Zenoh, no torch): the service hands in its counters and the shards' and pool's
latest stats; this module turns them into one row per iteration and decides when the run is done.
"""

from __future__ import annotations

import csv
from pathlib import Path
from typing import Any

import numpy as np

from shared.config import SUCCESS_STOP, RunConfig
from shared.protocol.transitions import SOURCE_NAMES


def progress_columns(num_shards: int) -> list[str]:
    cols = [
        "iteration", "time_s", "env_steps", "episodes", "episodes_this_iter", "success_rate",
        "episode_reward_mean", "episode_len_mean", "learner_updates", "samples_trained", "samples_per_s",
        "updates_per_s", "critic_loss", "actor_loss", "mean_q", "q_bound", "td_abs_mean", "alpha", "entropy",
        "weights_version", "pool_episodes",
        "pool_transitions", "zone_human_total", "zone_pool_total", "samples_per_insert", "inserts_deferred",
        "samples_refused", "replay_ratio", "sampled_human_share", "sampled_pool_share",
    ]  # fmt: skip
    for k in range(num_shards):
        cols += [f"shard{k}_size", f"shard{k}_zone_human", f"shard{k}_zone_pool", f"shard{k}_zone_agent"]
    return cols


# Columns added after runs were committed with progress.csv files: a resumed older run gets them empty.
ADDED_COLUMNS = frozenset({"q_bound"})


def _opt(value: Any, digits: int) -> float | str:
    """A metric rounded, or "" where the learner has none (e.g. alpha for DDPG)."""
    return "" if value is None else round(float(value), digits)


class IterationLog:
    """Collects episodes between two closes; `close` writes a progress.csv row and returns it."""

    def __init__(self, cfg: RunConfig, path: Path):
        self.cfg = cfg
        self.path = path
        self.columns = progress_columns(cfg.replay.num_shards)
        self.iteration = 0
        self.window: list[tuple[float, int, bool]] = []
        # The success rate of the last and of the best iteration that counts (stop.min_episodes episodes
        # or more, as for the stop rule), and how many counted: an iteration of fewer episodes says little.
        self.best_success = 0.0
        self.last_success = 0.0
        self.counted = 0
        # (successes, episodes) of the last stop.success_window closed iterations, for the stop rule.
        self.recent: list[tuple[int, int]] = []
        # The shards' sampled transitions by source at the last close (summed), for each iteration's shares.
        self.sampled: dict[str, int] = {}
        self._file: Any = None
        self._csv: Any = None

    def open(self, resume_at: int | None = None) -> int:
        """Start progress.csv, or with `resume_at` (the iteration of the checkpoint resumed from) keep
        its rows up to that iteration, each once, and append after them. Returns the rows kept.

        Rows after the checkpoint (closed after it, lost with the learner that died) are dropped: the
        resumed learner closes those iterations again from the checkpoint's state.
        """
        kept: list[dict[str, str]] = []
        if resume_at is not None and self.path.is_file():
            with open(self.path, newline="") as f:
                reader = csv.DictReader(f)
                missing = [c for c in self.columns if c not in (reader.fieldnames or self.columns)]
                extra = [c for c in reader.fieldnames or () if c not in self.columns]
                # A file of an older der lacks only columns added since: its rows keep them empty.
                if extra or not set(missing) <= ADDED_COLUMNS:
                    raise ValueError(
                        f"{self.path}: its columns differ from this run's (missing {missing[:6]}, extra "
                        f"{extra[:6]}): replay.num_shards changed, or an older der wrote it; resume with "
                        "the run's own config and der version"
                    )
                seen: set[int] = set()
                for row in reader:
                    it = int(row["iteration"])
                    if it <= resume_at and it not in seen:
                        seen.add(it)
                        kept.append(row)
        tmp = self.path.with_suffix(".csv.tmp")
        with open(tmp, "w", newline="") as f:
            w = csv.DictWriter(f, fieldnames=self.columns)
            w.writeheader()
            w.writerows(kept)
        tmp.replace(self.path)
        self._file = open(self.path, "a", newline="")  # noqa: SIM115 - closed in close_file
        self._csv = csv.DictWriter(self._file, fieldnames=self.columns)
        return len(kept)

    def state(self) -> dict[str, Any]:
        return {
            "iteration": self.iteration,
            "best_success": self.best_success,
            "last_success": self.last_success,
            "counted": self.counted,
            "recent": [list(r) for r in self.recent],
            "sampled": dict(self.sampled),
        }

    def load_state(self, state: dict[str, Any]) -> None:
        self.iteration = int(state["iteration"])
        self.best_success = float(state["best_success"])
        self.last_success = float(state["last_success"])
        self.counted = int(state.get("counted", 0))  # absent in checkpoints of older runs
        recent = state.get("recent", [])  # absent in checkpoints of older runs: the window starts empty
        self.recent = [(int(wins), int(n)) for wins, n in recent][-self.cfg.stop.success_window :]
        self.sampled = {str(k): int(v) for k, v in state.get("sampled", {}).items()}

    def add_episode(self, episode_return: float, length: int, success: bool) -> None:
        self.window.append((episode_return, length, success))

    def close(self, state: dict[str, Any], shard_stats: dict[int, dict[str, Any]],
              pool_stats: dict[str, Any]) -> dict[str, Any]:  # fmt: skip
        """Close the iteration: `state` has time_s, dt, env_steps, episodes, updates, samples (and the
        iteration's start values updates0 / samples0), metrics and weights_version."""
        self.iteration += 1
        dt = max(state["dt"], 1e-9)
        returns = [w[0] for w in self.window]
        success_rate = float(np.mean([w[2] for w in self.window])) if self.window else 0.0
        metrics = state["metrics"]
        row: dict[str, Any] = {
            "iteration": self.iteration,
            "time_s": round(state["time_s"], 3),
            "env_steps": state["env_steps"],
            "episodes": state["episodes"],
            "episodes_this_iter": len(self.window),
            "success_rate": round(success_rate, 4),
            "episode_reward_mean": round(float(np.mean(returns)), 4) if returns else "",
            "episode_len_mean": round(float(np.mean([w[1] for w in self.window])), 2) if self.window else "",
            "learner_updates": state["updates"],
            "samples_trained": state["samples"],
            "samples_per_s": round((state["samples"] - state["samples0"]) / dt, 1),
            "updates_per_s": round((state["updates"] - state["updates0"]) / dt, 2),
            "critic_loss": round(metrics.get("critic_loss", float("nan")), 6),
            "actor_loss": round(metrics.get("actor_loss", float("nan")), 6),
            "mean_q": round(metrics.get("mean_q", float("nan")), 4),
            # The range the rewards allow Q (services/learner/q_range.py): |mean_q| well above it is
            # divergence.
            "q_bound": _opt(state.get("q_bound") or None, 4),
            # Mean |TD| of the last batch, and SAC's temperature and policy entropy (empty for DDPG/TD3).
            "td_abs_mean": _opt(metrics.get("td_abs_mean"), 6),
            "alpha": _opt(metrics.get("alpha"), 6),
            "entropy": _opt(metrics.get("entropy"), 4),
            "weights_version": state["weights_version"],
            "pool_episodes": pool_stats.get("episodes", 0),
            "pool_transitions": pool_stats.get("transitions", 0),
        }
        human = pool = 0
        for k in range(self.cfg.replay.num_shards):
            shard = shard_stats.get(k, {}).get("shard", {})
            zone = shard.get("zone_by_source", {})
            row[f"shard{k}_size"] = shard.get("size", 0)
            row[f"shard{k}_zone_human"] = zone.get("human_demo", 0)
            row[f"shard{k}_zone_pool"] = zone.get("pool_demo", 0)
            row[f"shard{k}_zone_agent"] = zone.get("agent", 0)
            human += zone.get("human_demo", 0)
            pool += zone.get("pool_demo", 0)
        row["zone_human_total"], row["zone_pool_total"] = human, pool
        # Samples per agent transition inserted, and how often the shards held either side back. With rate
        # control (replay.samples_per_insert) it is the ratio the shards hold: samples counted from each
        # shard's min_size on; without, all trained samples over all inserted transitions.
        rates = [v["rate"] for v in shard_stats.values() if isinstance(v.get("rate"), dict)]
        if rates:
            inserted = sum(max(int(r["inserted"]) - int(r["min_size"]), 0) for r in rates)
            sampled = sum(int(r["sampled"]) for r in rates)
        else:
            inserted = sum(
                int(v.get("shard", {}).get("inserted", {}).get("agent", 0)) for v in shard_stats.values()
            )
            sampled = state["samples"]
        row["samples_per_insert"] = round(sampled / inserted, 4) if inserted else ""
        row["inserts_deferred"] = sum(int(v.get("inserts_deferred", 0)) for v in shard_stats.values())
        row["samples_refused"] = sum(int(v.get("samples_refused", 0)) for v in shard_stats.values())
        # Trained samples per env step over the run, from the learner's own counts (env steps of finished
        # episodes): what learner.replay_ratio sets, whether or not rate control is on.
        row["replay_ratio"] = round(state["samples"] / state["env_steps"], 4) if state["env_steps"] else ""
        row.update(self._sampled_shares(shard_stats))
        if self._csv is not None:
            self._csv.writerow(row)
            self._file.flush()
        if len(self.window) >= self.cfg.stop.min_episodes:
            self.last_success = success_rate
            self.best_success = max(self.best_success, success_rate)
            self.counted += 1
        wins = sum(1 for w in self.window if w[2])
        self.recent = [*self.recent, (wins, len(self.window))][-self.cfg.stop.success_window :]
        self.window = []
        return row

    def _sampled_shares(self, shard_stats: dict[int, dict[str, Any]]) -> dict[str, float | str]:
        """The shares of human and pool demos among the transitions the shards handed out in samples
        since the last close: how much of this iteration's training came from the demo zones. Empty when
        none was sampled. A shard whose count went down (restarted without its state) counts from 0."""
        now = {
            source: sum(int(v.get("shard", {}).get("sampled_by_source", {}).get(source, 0))
                        for v in shard_stats.values())
            for source in SOURCE_NAMES.values()
        }  # fmt: skip
        delta = {k: n - self.sampled.get(k, 0) for k, n in now.items()}
        if min(delta.values()) < 0:
            delta = now
        self.sampled = now
        total = sum(delta.values())
        if total == 0:
            return {"sampled_human_share": "", "sampled_pool_share": ""}
        return {
            "sampled_human_share": round(delta["human_demo"] / total, 4),
            "sampled_pool_share": round(delta["pool_demo"] / total, 4),
        }

    def stop_reason(self, row: dict[str, Any], elapsed_s: float) -> str | None:
        """The stop rule this row meets (success rate, iterations, time budget), or None."""
        st = self.cfg.stop
        if st.success_rate is not None:
            rate, episodes = self.window_success()
            if episodes >= st.min_episodes and rate >= st.success_rate:
                over = f" over the last {len(self.recent)} iterations" if st.success_window > 1 else ""
                return f"{SUCCESS_STOP} {rate:.3f}{over} >= {st.success_rate}"
        if st.iterations is not None and self.iteration >= st.iterations:
            return f"reached {st.iterations} iterations"
        if st.time_s is not None and elapsed_s >= st.time_s:
            return f"time budget {st.time_s:g} s spent"
        if st.env_steps is not None and int(row["env_steps"]) >= st.env_steps:
            return f"env step budget {st.env_steps} reached"
        return None

    def window_success(self) -> tuple[float, int]:
        """The success rate over the episodes of the last stop.success_window closed iterations
        (episode-weighted, as `der plot --smooth` computes it) and how many episodes that is."""
        episodes = sum(n for _, n in self.recent)
        if episodes == 0:
            return 0.0, 0
        return sum(wins for wins, _ in self.recent) / episodes, episodes

    def close_file(self) -> None:
        if self._file is not None:
            self._file.close()
            self._file = None


EPISODE_COLUMNS = ["time_s", "env_steps", "actor_id", "worker", "episode_id", "episode_return", "length",
                   "success", "policy_version"]  # fmt: skip


class EpisodeLog:
    """episodes.csv: one row per episode the learner counted, with the run's env steps and training time at
    that moment, so curves can be drawn per env step or per second at any resolution (bench_learners)."""

    def __init__(self, path: Path) -> None:
        self.path = path
        self._file: Any = None
        self._csv: csv.writer | None = None

    def open(self, resume_env_steps: int | None = None) -> None:
        """Start the file, or on resume keep the rows up to the checkpoint's env steps and append."""
        kept: list[list[str]] = []
        if resume_env_steps is not None and self.path.is_file():
            with open(self.path, newline="") as f:
                reader = csv.reader(f)
                header = next(reader, None)
                if header == EPISODE_COLUMNS:
                    for row in reader:
                        try:
                            if int(row[1]) <= resume_env_steps:
                                kept.append(row)
                        except (IndexError, ValueError):  # a torn last line of a killed learner
                            continue
        tmp = self.path.with_suffix(".csv.tmp")
        with open(tmp, "w", newline="") as f:
            w = csv.writer(f)
            w.writerow(EPISODE_COLUMNS)
            w.writerows(kept)
        tmp.replace(self.path)
        self._file = open(self.path, "a", newline="")  # noqa: SIM115 - closed in close_file
        self._csv = csv.writer(self._file)

    def add(self, time_s: float, env_steps: int, actor_id: str, worker: int, episode_id: int,
            episode_return: float, length: int, success: bool, policy_version: int) -> None:  # fmt: skip
        if self._csv is not None:
            row = [round(time_s, 3), env_steps, actor_id, worker, episode_id, round(float(episode_return), 6),
                   length, int(success), policy_version]  # fmt: skip
            self._csv.writerow(row)

    def flush(self) -> None:
        if self._file is not None:
            self._file.flush()

    def close_file(self) -> None:
        if self._file is not None:
            self._file.close()
            self._file = None
