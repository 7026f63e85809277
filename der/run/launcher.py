"""Starts a run's services on this machine (`der run`) as processes of their own, each with its log, and
stops them: SIGTERM in the order that loses nothing, then a deadline, then SIGKILL. A service that exits
while the run goes on is reported with the last error line of its log.
"""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import time
from pathlib import Path

from der.run.provenance import record_code
from shared.config import RunConfig, config_to_yaml
from shared.service.base import SUPERVISOR_ENV

SERVICE_STOP_S = 6.0


# An actor's worker processes end one after another on a small machine (each tears down torch and a
# Zenoh session: 30 of them took longer than SERVICE_STOP_S on 2 cores), so its deadline grows with them.
WORKER_STOP_S = 0.3


# ---- der run ---------------------------------------------------------------------------------------
class StartFailure(RuntimeError):
    """A service of `der run` failed to start, or crashed once too often; the run cannot go on."""

    def __init__(self, name: str, reason: str, log: Path):
        super().__init__(f"{name} {reason}")
        self.name, self.reason, self.log = name, reason, log


def last_error_line(log: Path, offset: int = 0) -> str | None:
    """The last `error: ...` line a service wrote to its log after `offset` (shared.service.cli.fail)."""
    try:
        with open(log, "rb") as f:
            f.seek(offset)
            text = f.read().decode(errors="replace")
    except OSError:
        return None
    errors = [ln.strip() for ln in text.splitlines() if ln.startswith("error: ")]
    return errors[-1].removeprefix("error: ") if errors else None


def exit_reason(code: int, error: str | None) -> str:
    if error:
        return error
    if code < 0:
        return (
            f"killed by {signal.Signals(-code).name}"
            if -code in signal.valid_signals()
            else f"signal {-code}"
        )
    return "no error line in its log"


class Launcher:
    """Starts each service as its own process (the per-service CLIs), watches them, stops them.

    A service has started once its liveliness token is seen. One that exits before that failed to
    start: the run stops (StartFailure). One that crashes after it started is restarted, up to
    MAX_RESTARTS times: a shard or the pool with --restore (its checkpoint and write-ahead log bring back
    everything it had acknowledged), the learner with --resume (its newest checkpoint). A learner that
    exits 0 has met its stop rule: that ends the run.
    """

    MAX_RESTARTS = 3

    def __init__(self, cfg: RunConfig, log_level: str, start_timeout_s: float = 300.0):
        self.cfg = cfg
        self.log_level = log_level
        self.start_timeout_s = start_timeout_s
        self.run_dir = cfg.run_dir
        self.procs: dict[str, subprocess.Popen] = {}
        self.restarts: dict[str, int] = {}
        self.commands: dict[str, list[str]] = {}
        self.members: dict[str, tuple[str, str]] = {}  # service name -> (role, instance) of its token
        self.started: dict[str, bool] = {}
        self.spawned_at: dict[str, float] = {}
        self.log_offset: dict[str, int] = {}  # where this incarnation's output starts in its log

    def service_commands(self, config_path: Path) -> dict[str, list[str]]:
        base = [str(config_path), "--run-id", self.cfg.run_id, "--log-level", self.log_level]
        py = [sys.executable, "-m"]
        cmds = {"pool": [*py, "services.pool", *base]}
        self.members = {"pool": ("pool", "0")}
        for k in range(self.cfg.replay.num_shards):
            cmds[f"replay-{k}"] = [*py, "services.replay", *base, "--shard-id", str(k)]
            self.members[f"replay-{k}"] = ("replay", str(k))
        cmds["learner"] = [*py, "services.learner", *base]
        cmds["actor-0"] = [*py, "services.actor", *base, "--actor-id", "0"]
        self.members["learner"] = ("learner", "0")
        self.members["actor-0"] = ("actor", "0")
        return cmds

    def log_path(self, name: str) -> Path:
        return self.run_dir / "logs" / f"{name}.log"

    def start(self, resume: bool = False, fresh: bool = False) -> None:
        """Start every service; with `resume`, shards and the pool restore, the learner resumes (and with
        `fresh` starts afresh when it has no checkpoint that loads)."""
        self.run_dir.mkdir(parents=True, exist_ok=True)
        (self.run_dir / "logs").mkdir(exist_ok=True)
        config_path = self.run_dir / "config.yaml"
        config_path.write_text(config_to_yaml(self.cfg))
        record_code(self.run_dir, resumed=resume)
        self.commands = self.service_commands(config_path)
        for name in self.commands:
            self._spawn(name, restore=resume and (name == "learner" or name in self.restorable), fresh=fresh)

    @property
    def restorable(self) -> list[str]:
        """Services that keep durable state (restarted with --restore)."""
        return [n for n in self.commands if n == "pool" or n.startswith("replay-")]

    def _spawn(self, name: str, restore: bool = False, fresh: bool = False) -> None:
        log = open(self.log_path(name), "ab")  # noqa: SIM115 - owned by the child
        self.log_offset[name] = log.tell()
        # The service stops by itself if this process dies (SIGKILL): shared/service/base.py, SUPERVISOR_ENV.
        env = {**os.environ, "PYTHONUNBUFFERED": "1", SUPERVISOR_ENV: str(os.getpid())}
        flag = "--resume" if name == "learner" else "--restore"
        cmd = [*self.commands[name], *([flag] if restore else [])]
        if restore and name == "learner" and fresh:
            cmd.append("--fresh")
        # A session of its own: Ctrl-C in a terminal signals the foreground process group, which then holds
        # `der run` alone, and it stops the services in their order (stop()) instead of all at once.
        self.procs[name] = subprocess.Popen(
            cmd,
            stdout=log,
            stderr=subprocess.STDOUT,
            stdin=subprocess.DEVNULL,
            env=env,
            start_new_session=True,
        )
        log.close()
        self.started[name] = False
        self.spawned_at[name] = time.monotonic()

    def exit_reason(self, name: str) -> str:
        """Why the last incarnation of a service ended: its error line, or the signal that killed it."""
        code = self.procs[name].returncode
        return exit_reason(code, last_error_line(self.log_path(name), self.log_offset.get(name, 0)))

    def all_started(self) -> bool:
        return bool(self.started) and all(self.started.values())

    def check(self, alive: dict[str, list[str]]) -> list[str]:
        """Note who started (`alive`: role -> instances holding a token now), restart crashed services;
        returns what happened. Raises StartFailure for a service that cannot start or keeps crashing."""
        for name, (role, instance) in self.members.items():
            if name in self.procs and instance in alive.get(role, ()):
                self.started[name] = True
        events = []
        now = time.monotonic()
        for name, p in list(self.procs.items()):
            code = p.poll()
            if code is None:
                if not self.started[name] and now - self.spawned_at[name] > self.start_timeout_s:
                    raise StartFailure(
                        name, f"did not start within {self.start_timeout_s:g} s", self.log_path(name)
                    )
                continue
            why = self.exit_reason(name)
            if not self.started[name]:
                raise StartFailure(name, f"failed to start (exit code {code}): {why}", self.log_path(name))
            if name == "learner" and code == 0:
                continue  # it stopped by its stop rule: the run ends (cmd_run sees its Done)
            n = self.restarts.get(name, 0)
            if n >= self.MAX_RESTARTS:
                raise StartFailure(
                    name, f"crashed again after {n} restarts (exit code {code}): {why}", self.log_path(name)
                )
            self.restarts[name] = n + 1
            restore = name == "learner" or (self.cfg.persist.enabled and name in self.restorable)
            events.append(
                f"{name} crashed (exit code {code}: {why}); restarting ({n + 1}/{self.MAX_RESTARTS})"
                + (" from its checkpoint" if restore else "")
            )
            # A learner that crashed before its first checkpoint starts afresh; one whose checkpoints all
            # fail to load refuses to start (exit 2), which ends the run with its reason.
            self._spawn(name, restore=restore, fresh=not any((self.run_dir / "checkpoints").glob("*.pt")))
        return events

    def stop(self) -> None:
        """SIGTERM in dependency order: the learner (it checkpoints and writes the summary), then the
        actor (its last fragments still get acknowledged), then the shards and the pool."""
        groups = [["learner"], [n for n in self.procs if n.startswith("actor")]]
        groups.append([n for n in self.procs if not any(n in g for g in groups)])
        for group in groups:
            for name in group:
                if self.procs[name].poll() is None:
                    self.procs[name].send_signal(signal.SIGTERM)
            within = SERVICE_STOP_S + (
                WORKER_STOP_S * self.cfg.actor.workers if any(n.startswith("actor") for n in group) else 0
            )
            deadline = time.monotonic() + within
            for name in group:
                p = self.procs[name]
                try:
                    p.wait(timeout=max(0.1, deadline - time.monotonic()))
                except subprocess.TimeoutExpired:
                    print(f"warning: {name} did not stop within {within:g} s; killing it", file=sys.stderr)
                    p.kill()
                    p.wait()
