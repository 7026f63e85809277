"""Run configuration: YAML files in configs/, validated by pydantic; every field has a one-line doc."""

from __future__ import annotations

import secrets
import sys
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any, Literal

import yaml
from pydantic import BaseModel, ConfigDict, Field, ValidationError, model_validator

STRUCTURES = ("none", "one_shot_all", "all_shots_all", "one_shot_each")


class Section(BaseModel):
    model_config = ConfigDict(extra="forbid", validate_assignment=True)


class EnvConfig(Section):
    id: str = Field("point-insertion", description="gymnasium env id or alias (point-insertion)")
    kwargs: dict[str, Any] = Field(default_factory=dict, description="keyword arguments for gymnasium.make")
    success: Literal["auto", "info", "terminated", "return_threshold"] = Field(
        "auto",
        description="success rule: info['is_success'] (auto when set), terminated-not-truncated, or return",
    )
    return_threshold: float | None = Field(
        None, description="episode return counted as success (return_threshold)"
    )

    @model_validator(mode="after")
    def _threshold(self) -> EnvConfig:
        if self.success == "return_threshold" and self.return_threshold is None:
            raise ValueError("env.return_threshold must be set when env.success is 'return_threshold'")
        return self


class ReplayConfig(Section):
    num_shards: int = Field(2, ge=1, le=256, description="number of replay shards (paper: 6)")
    capacity_total: int = Field(
        2_000_000, ge=100, description="transitions over all shards (paper: 2,000,000)"
    )
    alpha: float = Field(0.5, ge=0.0, le=1.0, description="PER priority exponent")
    beta: float = Field(0.4, ge=0.0, le=1.0, description="PER importance-sampling exponent")
    eps: float = Field(1e-6, gt=0.0, description="added to |TD error| so no priority is zero")
    demo_fraction: float = Field(
        0.01,
        gt=0.0,
        lt=0.5,
        description="least demo zone size as a fraction of a shard (it grows to hold "
        "the human demos and one episode more)",
    )
    structure: Literal["none", "one_shot_all", "all_shots_all", "one_shot_each"] = Field(
        "none", description="how human demos are preloaded into the shards (paper Sec. 3.2)"
    )
    protect_human_demos: bool = Field(False, description="DER on: never evict human demos from the zone")
    demo_priority: Literal["td", "top", "bonus"] = Field(
        "td",
        description="priority of the zone's demos (human and pool) after the learner's updates: td (like any "
        "row: |TD| + eps; they enter at max priority), top (the highest priority the shard has seen, as the "
        "paper's 'kept with top priorities'), bonus (|TD| + demo_priority_bonus, DDPGfD's epsilon_D)",
    )
    demo_priority_bonus: float = Field(1.0, ge=0.0, description="demo_priority=bonus: added to a demo's |TD|")
    samples_per_insert: float | None = Field(
        None, gt=0.0,
        description="rate control (Reverb's samples per insert): each shard keeps trained samples per agent "
        "transition inserted near this, deferring inserts (actors slow down) or refusing samples (the "
        "learner waits) beyond the tolerance; None: off",
    )  # fmt: skip
    prefetch: bool = Field(
        True,
        description="sample the learner's next batch while idle and apply its priority updates while idle, "
        "so a sample query is answered at once; a batch may then be sampled before the previous update's "
        "priorities are applied (one more batch of staleness than the learner's requests in flight). "
        "False: each batch sampled when asked, after every update received",
    )
    rate_tolerance: float | None = Field(
        None, gt=0.0,
        description="samples the ratio may drift either way; None: 2 x (train batch + SPI x fragment), the "
        "least that can never deadlock doubled",
    )  # fmt: skip

    @property
    def shard_capacity(self) -> int:
        return self.capacity_total // self.num_shards


class DemosConfig(Section):
    source: Literal["scripted", "files"] = Field(
        "scripted",
        description="where human demos come from: the task's scripted demonstrator, or der-demo files in "
        "demos.path (see shared/demos/files.py)",
    )
    count: int = Field(
        6, ge=0, le=1000, description="number of human demos (paper: 6; at least 1 unless structure is none)"
    )
    seed: int = Field(12345, description="seed of the scripted demo episodes")
    path: str | None = Field(None, description="directory of *.npz demo files (demos.source = files)")


class DERConfig(Section):
    enabled: bool = Field(
        True, description="Dynamic Experience Replay on: refresh the demo zones from the pool"
    )
    refresh_interval: int | None = Field(
        5000, ge=1, description="inserted transitions per shard between two zone refreshes"
    )
    refresh_interval_s: float | None = Field(None, gt=0, description="or: seconds between two zone refreshes")

    @model_validator(mode="after")
    def _some_interval(self) -> DERConfig:
        if self.enabled and self.refresh_interval is None and self.refresh_interval_s is None:
            raise ValueError("der.refresh_interval or der.refresh_interval_s must be set when der.enabled")
        return self


class PoolConfig(Section):
    capacity_episodes: int = Field(1000, ge=1, description="successful episodes held (oldest dropped first)")
    capacity_transitions: int = Field(1_000_000, ge=1, description="transitions held over all episodes")
    capacity_bytes: int = Field(
        1024 * 1024 * 1024, ge=1024, description="bytes of stored episodes (their wire size) held at most"
    )


class PersistConfig(Section):
    """Durable state of the shards and the pool (shared/service/persist.py; docs/architecture.md,
    Durability)."""

    enabled: bool = Field(
        True, description="write-ahead log + checkpoints under <run_dir>/state/ (off: state is in RAM only)"
    )
    checkpoint_every_s: float | None = Field(
        300.0, gt=0.0,
        description="seconds between periodic checkpoints (None: only at stop and on a checkpoint query); "
        "it bounds the WAL a restart replays, not what a crash loses (the WAL keeps that)",
    )  # fmt: skip
    checkpoint_wal_bytes: int = Field(
        128 * 1024 * 1024, ge=1024,
        description="checkpoint early once the current WAL segment reaches this (bounds restore time)",
    )  # fmt: skip
    keep: int = Field(2, ge=1, le=100, description="checkpoints kept (the newest; older are deleted)")
    wal_fsync_s: float = Field(
        1.0, ge=0.0,
        description="fsync the WAL this often: the most acknowledged data a host crash (not a process "
        "crash, which loses none) can lose",
    )  # fmt: skip


class ActorConfig(Section):
    workers: int = Field(2, ge=1, le=512, description="env worker processes per actor service")
    sample_batch_size: int = Field(
        50, ge=1, le=10_000, description="transitions per fragment sent to a shard"
    )
    n_step: int = Field(3, ge=1, le=100, description="n of the n-step returns (computed on the worker)")
    gamma: float = Field(0.99, gt=0.0, le=1.0, description="discount factor")
    weight_sync_steps: int = Field(
        800,
        ge=1,
        description="env steps of the actor in all between weight pulls: each of its W workers pulls every "
        "ceil(N / W) of its own steps, so the policy a worker acts with lags the learner by the same env "
        "steps whatever W (RLlib's 400 per worker is this default at 2 workers)",
    )
    weight_sync_s: float | None = Field(
        30.0,
        gt=0,
        le=3600,
        description="a worker also pulls weights once this many seconds have passed since its last pull, "
        "whatever its steps: a slow or paced worker (many per core) acts on weights at most this old "
        "(null: by steps only)",
    )
    noise_scale: float = Field(
        0.1, ge=0.0, description="OU noise scale before the per-worker 0.4^(1+7i/(N-1))"
    )
    noise_type: Literal["ou", "gaussian"] = Field(
        "ou", description="exploration noise: Ornstein-Uhlenbeck (paper, RLlib) or independent Gaussian"
    )
    ou_theta: float = Field(0.15, ge=0.0, description="OU mean reversion")
    ou_sigma: float = Field(0.2, ge=0.0, description="OU diffusion")
    exploration_steps: int = Field(
        2000,
        ge=0,
        description="uniform random actions for the actor's first N env steps in all: each of its W workers "
        "takes ceil(N / W), so the warm-up does not grow with W (RLlib's 1,000 per worker is this default "
        "at 2 workers)",
    )
    max_steps_per_s: float | None = Field(
        None, gt=0.0, description="cap on each worker's env steps per second (leave CPU to the learner)"
    )
    envs_per_process: int = Field(
        1,
        ge=1,
        le=64,
        description="workers one worker process runs, each in a thread with its own env, noise, index and "
        "Zenoh session: paced workers (a few percent of a core each) share one interpreter's memory "
        "instead of paying for one each. A process that loses one of them (a crash) is restarted whole; "
        "1: a process a worker",
    )
    start_method: Literal["spawn", "forkserver"] = Field(
        "spawn",
        description="how worker processes start: spawn (each a fresh interpreter that imports numpy, "
        "PyBullet and Zenoh itself) or forkserver (forked from one clean process that imported them once, "
        "before any Zenoh session: the workers share those pages)",
    )
    nice: int = Field(
        19,
        ge=0,
        le=19,
        description="niceness of the worker processes: on a host they share with the learner they yield the "
        "CPU to it, so many workers slow themselves rather than the learner's updates per env step (0: as "
        "every other process)",
    )
    ack_timeout_s: float = Field(2.0, gt=0.0, description="resend an unacknowledged message after this long")
    max_unacked: int = Field(64, ge=1, description="messages in flight before the worker waits for acks")
    max_attempts: int = Field(5, ge=1, description="sends of one message before it is counted dropped")


class LearnerConfig(Section):
    algorithm: Literal["ddpg", "td3", "sac"] = Field(
        "ddpg",
        description="ddpg (the paper's Ape-X DDPG), td3 (twin critics, smoothed targets, delayed actor) or "
        "sac (Gaussian policy, learned entropy temperature); workers act to match",
    )
    hidden: list[int] = Field(default_factory=lambda: [64, 64], description="hidden layer sizes of both nets")
    actor_lr: float = Field(1e-3, gt=0.0, description="Adam learning rate of the actor")
    critic_lr: float = Field(1e-3, gt=0.0, description="Adam learning rate of the critic")
    actor_loss_coeff: float = Field(0.1, gt=0.0, description="actor loss coefficient (paper appendix)")
    critic_loss_coeff: float = Field(1.0, gt=0.0, description="critic loss coefficient")
    huber_delta: float = Field(1.0, gt=0.0, description="Huber loss threshold of the critic")
    critic_loss: Literal["huber", "mse"] = Field(
        "huber", description="per-row critic loss: huber (RLlib Ape-X) or mse (SB3, the TD3 and SAC papers)"
    )
    target_update_samples: int = Field(
        50_000, ge=1, description="with target_tau None: hard target copy every N trained samples"
    )
    target_tau: float | None = Field(
        0.005, gt=0.0, le=1.0,
        description="Polyak target averaging per target step (as SB3, TD3 and SAC); None: hard copies every "
        "target_update_samples (the paper's Ape-X DDPG; configs/peg-in-hole.yaml and lap-joint.yaml)",
    )  # fmt: skip
    policy_delay: int = Field(2, ge=1, description="td3: critic steps per actor and target step")
    target_noise: float = Field(0.2, ge=0.0, description="td3: std of the target action's smoothing noise")
    target_noise_clip: float = Field(0.5, ge=0.0, description="td3: that noise is clipped to +-this")
    init_alpha: float = Field(1.0, gt=0.0, description="sac: initial entropy temperature")
    learn_alpha: bool = Field(True, description="sac: learn the temperature towards target_entropy")
    alpha_lr: float | None = Field(None, gt=0.0, description="sac: Adam rate of log alpha (None: actor_lr)")
    target_entropy: float | None = Field(None, description="sac: entropy target (None: -action dims)")
    l2_reg: float = Field(1e-6, ge=0.0, description="l2 regularisation of both nets")
    train_batch_size: int = Field(512, ge=1, le=65_536, description="transitions per learner update")
    learning_starts: int = Field(
        50_000,
        ge=1,
        description="agent env steps (transitions the actors sent) before training "
        "starts; demos in the zones do not count",
    )
    requests_in_flight: int = Field(2, ge=1, le=64, description="sample queries kept outstanding")
    sample_timeout_s: float = Field(
        2.0, gt=0.0, le=60.0, description="a sample query unanswered this long is given up (its slot reused)"
    )
    replay_ratio: float | None = Field(
        None, gt=0.0,
        description="trained samples per env step to hold (sample efficiency as a setting; SB3's "
        "train_freq=1, gradient_steps=1 at batch B is B): the shards' rate control keeps it, slowing the "
        "actors or the learner, whichever is ahead (sets replay.samples_per_insert); None: as fast as each "
        "side goes",
    )  # fmt: skip
    max_replay_ratio: float | None = Field(
        None, gt=0.0, description="cap on trained samples per env step (None: train as fast as possible)"
    )
    min_iter_time_s: float = Field(20.0, gt=0.0, description="an iteration closes after at least this long")
    publish_every_updates: int = Field(20, ge=1, description="new weight version every N updates")
    checkpoint_every_iters: int = Field(
        10, ge=1, description="checkpoint every K iterations (and at the end)"
    )
    obs_norm: bool = Field(
        True,
        description="normalise observations by the running mean/std of the workers' observations (false: "
        "the statistics are never updated, so observations reach the nets as they are, clipped to "
        "+-obs_clip; raise obs_clip to keep large raw values)",
    )
    obs_norm_freeze_steps: int | None = Field(
        None,
        ge=1,
        description="with obs_norm on, hold the statistics once this many agent env steps are counted (the "
        "scaling learnt early is kept and the nets' inputs stop shifting as a good policy's states narrow); "
        "None: update them for the whole run",
    )
    obs_clip: float = Field(5.0, gt=0.0, description="normalised observations are clipped to +-this")
    torch_threads: int = Field(1, ge=1, description="torch threads of the learner")
    tensorboard: bool = Field(
        True,
        description="TensorBoard scalars of every iteration under RUN_DIR/tensorboard "
        "(watch with: tensorboard --logdir runs/)",
    )


# How a learner's stop reason (summary.json's `reason`) begins when the run stopped at its success target;
# der plot holds such a seed's last value to the end of its arm's curve (der/results/load.py).
SUCCESS_STOP = "success_rate"
# How it begins when debug.integrity found a sampled row that does not fit its episode (der run exits 1).
INTEGRITY_STOP = "data integrity check failed"
# How it begins when no replay shard was live for stop.no_shard_s (der run exits 1): nothing to train on.
NO_SHARD_STOP = "no replay shard live"


class StopConfig(Section):
    success_rate: float | None = Field(
        0.9, ge=0.0, le=1.0, description="stop when an iteration (or success_window of them) reaches this"
    )
    min_episodes: int = Field(
        10, ge=1, description="episodes an iteration needs before its success rate counts"
    )
    success_window: int = Field(
        1,
        ge=1,
        description="iterations the success_rate rule pools, episode-weighted as `der plot --smooth K` "
        "does (1: each iteration alone; the window needs min_episodes episodes in all)",
    )
    iterations: int | None = Field(None, ge=1, description="stop after this many iterations")
    time_s: float | None = Field(None, gt=0.0, description="stop after this many seconds of training")
    env_steps: int | None = Field(
        None, ge=1, description="stop at the first iteration close with this many env steps counted"
    )
    no_shard_s: float | None = Field(
        300.0,
        gt=0.0,
        description="end the run (final checkpoint, summary, Done) once no replay shard has been live for "
        "this many seconds, from the learner's start or the last shard it saw: it has nothing to train on "
        "(null: wait for shards for ever)",
    )
    weights_refused_s: float | None = Field(
        180.0,
        gt=0.0,
        description="`der run` stops (exit 1, with the reason) once every worker has gone this many seconds "
        "without taking the learner's newer weights while refusing its replies (rejected.weights): the "
        "run can no longer learn. Longer than actor.weight_sync_s. A single such worker is a warning "
        "(null: warnings only)",
    )
    warn_rejected: int = Field(
        100,
        ge=1,
        description="`der run` names a service in its output each time this many more of the messages it "
        "received were refused (rejected, by kind), not only in the service's log",
    )


class SecurityConfig(Section):
    tls: bool = Field(
        False,
        description="mutual TLS on every Zenoh link, certificates from `der certs init` (tcp/ endpoints are "
        "then used as tls/; plain TCP is refused)",
    )
    certs_dir: str = Field(
        "certs", description="folder of ca.pem and <role>.pem / <role>.key (der certs init)"
    )
    ca: str | None = Field(None, description="CA certificate (default: <certs_dir>/ca.pem)")
    cert: str | None = Field(None, description="this service's certificate (default: <certs_dir>/<role>.pem)")
    key: str | None = Field(None, description="its private key (default: <certs_dir>/<role>.key)")
    verify_names: bool = Field(
        False,
        description="check that a peer's certificate names the host it is reached at (der certs --host)",
    )
    usrpwd_file: str | None = Field(
        None,
        description="Zenoh user/password file ('user:password' lines, der certs init writes one): each "
        "service logs in as its role; a lighter option than TLS, with no encryption",
    )
    acl: bool | None = Field(
        None, description="access-control rules per role, matched on certificates (unset: on with tls)"
    )
    acl_file: str | None = Field(
        None, description="a JSON access_control section to use instead of the generated one (der certs acl)"
    )
    connect_timeout_s: float = Field(
        10.0, gt=0, description="with security on, a service that reaches no peer within this fails"
    )

    @model_validator(mode="after")
    def _acl_needs_identity(self) -> SecurityConfig:
        if self.acl and not self.tls:
            raise ValueError(
                "bus.security.acl=true needs bus.security.tls=true: its rules match certificate names"
            )
        return self


class BusConfig(Section):
    mode: Literal["peer", "client"] = Field("peer", description="Zenoh session mode")
    hub: str | None = Field(
        "tcp/127.0.0.1:7447",
        description="well-known endpoint: the first service to start listens on it, every service connects",
    )
    listen: list[str] = Field(default_factory=list, description="extra Zenoh listen endpoints")
    connect: list[str] = Field(default_factory=list, description="extra Zenoh connect endpoints")
    multicast: bool = Field(False, description="Zenoh multicast scouting (off: explicit endpoints only)")
    lease_ms: int = Field(3000, ge=500, description="Zenoh link lease; a silent peer is dropped after it")
    shared_memory: bool = Field(
        True,
        description="Zenoh's shared-memory transport between processes on one host (messages over 3 KB; "
        "false: every message through the socket)",
    )
    shm_pool_mib: int = Field(
        16,
        ge=1,
        le=4096,
        description="each session's shared-memory pool (Zenoh's transport_optimization/pool_size, allocated "
        "when first used): every receiver on the host maps the pools of its senders, so many workers on one "
        "machine want a smaller one",
    )
    max_payload_bytes: int = Field(64 * 1024 * 1024, ge=1024, description="largest message a service accepts")
    inbox_max_bytes: int = Field(
        256 * 1024 * 1024, ge=1024,
        description="bytes a service queues between its Zenoh callbacks and its thread; beyond it data "
        "messages are dropped and counted (acked senders resend), control markers never",
    )  # fmt: skip
    security: SecurityConfig = Field(default_factory=SecurityConfig)


class DebugConfig(Section):
    integrity: bool = Field(
        False,
        description="data-integrity check (slow; for debugging): workers stamp every row with (sender, "
        "episode, step) and send each episode whole to the learner, shards keep the stamps, and the learner "
        "checks every sampled row against the episode it names; a row that does not fit stops the run "
        "with what differed (docs/experiments.md, issue 33)",
    )


class RunConfig(Section):
    run_id: str = Field("", description="run name; keys live under der/<run_id>/ (empty: generated)")
    seed: int = Field(0, description="base seed of the run")
    out_dir: str = Field("runs", description="parent folder of the run directory")
    env: EnvConfig = Field(default_factory=EnvConfig)
    replay: ReplayConfig = Field(default_factory=ReplayConfig)
    demos: DemosConfig = Field(default_factory=DemosConfig)
    der: DERConfig = Field(default_factory=DERConfig)
    pool: PoolConfig = Field(default_factory=PoolConfig)
    persist: PersistConfig = Field(default_factory=PersistConfig)
    actor: ActorConfig = Field(default_factory=ActorConfig)
    learner: LearnerConfig = Field(default_factory=LearnerConfig)
    stop: StopConfig = Field(default_factory=StopConfig)
    bus: BusConfig = Field(default_factory=BusConfig)
    debug: DebugConfig = Field(default_factory=DebugConfig)

    @property
    def run_dir(self) -> Path:
        return Path(self.out_dir) / self.run_id

    @property
    def needs_demos(self) -> bool:
        """Whether the shards preload human demos (every structure but none)."""
        return self.replay.structure != "none"

    @property
    def samples_per_insert(self) -> float | None:
        """The shards' rate-control target: replay.samples_per_insert, or learner.replay_ratio."""
        r = self.replay.samples_per_insert
        return r if r is not None else self.learner.replay_ratio

    @model_validator(mode="after")
    def _one_replay_ratio(self) -> RunConfig:
        r, spi = self.learner.replay_ratio, self.replay.samples_per_insert
        if r is not None and spi is not None and r != spi:
            raise ValueError(
                f"learner.replay_ratio ({r:g}) and replay.samples_per_insert ({spi:g}) are the same setting "
                "(trained samples per agent transition); set one of them"
            )
        return self

    @model_validator(mode="after")
    def _demos_for_structure(self) -> RunConfig:
        # Demo settings only matter when the structure preloads demos (issue 6).
        if not self.needs_demos:
            return self
        if self.demos.count < 1:
            raise ValueError(
                f"demos.count must be >= 1 when replay.structure is {self.replay.structure!r} "
                "(use replay.structure=none to train without human demos)"
            )
        if self.demos.source == "files" and not self.demos.path:
            raise ValueError("demos.path must name a directory of demo files when demos.source is 'files'")
        return self


class ConfigError(ValueError):
    """A config that does not validate; the message names every bad key."""


def _format_errors(e: ValidationError) -> str:
    lines = []
    for err in e.errors():
        key = ".".join(str(x) for x in err["loc"]) or "(root)"
        got = err.get("input")
        # A rule over several keys names them itself; the whole section it saw would only be noise.
        shown = "" if isinstance(got, dict) else f" (got {got!r})"
        msg = err["msg"].removeprefix("Value error, ")
        lines.append(f"  {key}: {msg}{shown}")
    return "invalid config:\n" + "\n".join(lines)


def parse_override(item: str) -> tuple[list[str], Any]:
    """'a.b=value' -> (['a', 'b'], YAML-parsed value)."""
    if "=" not in item:
        raise ConfigError(f"--set {item!r}: expected key=value")
    key, raw = item.split("=", 1)
    parts = [p for p in key.strip().split(".") if p]
    if not parts:
        raise ConfigError(f"--set {item!r}: empty key")
    try:
        value = yaml.safe_load(raw) if raw.strip() else ""
    except yaml.YAMLError as err:
        raise ConfigError(f"--set {key}: value {raw!r} is not valid YAML ({err})") from None
    return parts, value


def apply_overrides(data: dict[str, Any], overrides: list[str]) -> dict[str, Any]:
    """Apply dotted key=value overrides to a nested dict (new dict)."""
    out = yaml.safe_load(yaml.safe_dump(data)) or {}
    for item in overrides:
        parts, value = parse_override(item)
        node = out
        for p in parts[:-1]:
            nxt = node.setdefault(p, {})
            if not isinstance(nxt, dict):
                raise ConfigError(f"--set {'.'.join(parts)}: {p} is not a section")
            node = nxt
        node[parts[-1]] = value
    return out


def new_run_id() -> str:
    return time.strftime("%Y%m%d-%H%M%S") + "-" + secrets.token_hex(2)


def _overridden(overrides: list[str], key: list[str]) -> bool:
    """Whether an override sets `key` or a section holding it (or a key below it)."""
    for item in overrides:
        parts, _ = parse_override(item)
        n = min(len(parts), len(key))
        if parts[:n] == key[:n]:
            return True
    return False


def _drop_foreign_env_kwargs(data: dict[str, Any], overrides: list[str], warn: Callable[[str], None]) -> None:
    """--set env.id=OTHER keeps the file's env.kwargs only where OTHER accepts them (issue 6).

    The kwargs of a config file belong to its env; an env.id override without env.kwargs overrides drops
    the ones the new env's constructor does not take, with a warning, instead of failing inside
    gymnasium.make.
    """
    env = data.get("env")
    if not isinstance(env, dict) or not isinstance(env.get("kwargs"), dict) or not env["kwargs"]:
        return
    if not _overridden(overrides, ["env", "id"]) or _overridden(overrides, ["env", "kwargs"]):
        return
    from shared.envs import split_kwargs

    try:
        kept, dropped = split_kwargs(str(env.get("id")), env["kwargs"])
    except ValueError:
        return  # an unknown id: the run's checks name it
    if dropped:
        env["kwargs"] = kept
        warn(
            f"env.kwargs {', '.join(dropped)} of the config file do not apply to env.id {env.get('id')} "
            "(its constructor does not take them); dropped"
        )


def _print_warning(message: str) -> None:
    print(f"warning: {message}", file=sys.stderr)


def load_config(
    path: str | Path | None,
    overrides: list[str] | None = None,
    generate_run_id: bool = True,
    warn: Callable[[str], None] = _print_warning,
) -> RunConfig:
    """Load a YAML config, apply --set overrides, validate; fills run_id when empty.

    `warn` receives what was adjusted on the way (default: printed to stderr).
    """
    data: dict[str, Any] = {}
    if path is not None:
        p = Path(path)
        if not p.is_file():
            raise ConfigError(f"config file {str(p)!r} does not exist")
        try:
            data = yaml.safe_load(p.read_text()) or {}
        except yaml.YAMLError as err:
            raise ConfigError(f"{p}: not valid YAML ({err})") from None
        if not isinstance(data, dict):
            raise ConfigError(f"{p}: top level must be a mapping, got {type(data).__name__}")
    data = apply_overrides(data, overrides or [])
    _drop_foreign_env_kwargs(data, overrides or [], warn)
    try:
        cfg = RunConfig.model_validate(data)
    except ValidationError as e:
        raise ConfigError(_format_errors(e)) from None
    if not cfg.run_id and generate_run_id:
        cfg.run_id = new_run_id()
    if not cfg.run_id:
        return cfg
    from shared.protocol.keys import check_token

    try:
        check_token(cfg.run_id, "run_id")
    except ValueError as err:
        raise ConfigError(str(err)) from None
    return cfg


def config_to_yaml(cfg: RunConfig) -> str:
    return yaml.safe_dump(cfg.model_dump(mode="json"), sort_keys=False)
