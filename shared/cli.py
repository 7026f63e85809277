"""`der`: run a whole training on this machine, inspect live services, show configs.

der run CONFIG [--set key=value ...] [--out DIR]   start every service here and train (--check: only check)
der status [--run-id ID]                            live services (liveliness) and their stats
der config show CONFIG [--set key=value ...]        the resolved config with every default
der certs init DIR                                  a CA and per-role certificates (--certs DIR turns TLS on)
"""

from __future__ import annotations

import argparse
import contextlib
import json
import os
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path
from typing import Any

from shared.config import INTEGRITY_STOP, ConfigError, RunConfig, config_to_yaml, load_config
from shared.provenance import record_code

SERVICE_STOP_S = 6.0
# An actor's worker processes end one after another on a small machine (each tears down torch and a
# Zenoh session: 30 of them took longer than SERVICE_STOP_S on 2 cores), so its deadline grows with them.
WORKER_STOP_S = 0.3


def _load(args: argparse.Namespace) -> RunConfig:
    from shared.certs_cli import security_overrides

    overrides = [*security_overrides(args), *args.set]
    if getattr(args, "out", None):
        overrides.append(f"out_dir={args.out}")
    try:
        return load_config(args.config, overrides)
    except ConfigError as e:
        print(f"error: {e}", file=sys.stderr)
        raise SystemExit(2) from None


# ---- der run ---------------------------------------------------------------------------------------
class StartFailure(RuntimeError):
    """A service of `der run` failed to start, or crashed once too often; the run cannot go on."""

    def __init__(self, name: str, reason: str, log: Path):
        super().__init__(f"{name} {reason}")
        self.name, self.reason, self.log = name, reason, log


def last_error_line(log: Path, offset: int = 0) -> str | None:
    """The last `error: ...` line a service wrote to its log after `offset` (shared.service.fail)."""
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

    def start(self, resume: bool = False) -> None:
        """Start every service; with `resume`, shards and the pool restore, the learner resumes."""
        self.run_dir.mkdir(parents=True, exist_ok=True)
        (self.run_dir / "logs").mkdir(exist_ok=True)
        config_path = self.run_dir / "config.yaml"
        config_path.write_text(config_to_yaml(self.cfg))
        record_code(self.run_dir, resumed=resume)
        self.commands = self.service_commands(config_path)
        for name in self.commands:
            self._spawn(name, restore=resume and (name == "learner" or name in self.restorable))

    @property
    def restorable(self) -> list[str]:
        """Services that keep durable state (restarted with --restore)."""
        return [n for n in self.commands if n == "pool" or n.startswith("replay-")]

    def _spawn(self, name: str, restore: bool = False) -> None:
        log = open(self.log_path(name), "ab")  # noqa: SIM115 - owned by the child
        self.log_offset[name] = log.tell()
        env = {**os.environ, "PYTHONUNBUFFERED": "1"}
        flag = "--resume" if name == "learner" else "--restore"
        cmd = [*self.commands[name], *([flag] if restore else [])]
        self.procs[name] = subprocess.Popen(
            cmd, stdout=log, stderr=subprocess.STDOUT, stdin=subprocess.DEVNULL, env=env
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
            self._spawn(name, restore=restore)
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


def _progress_line(row: dict[str, Any]) -> str:
    return (
        f"iter {row['iteration']:>4}  t={row['time_s']:>7.1f}s  env_steps={row['env_steps']:>9}  "
        f"episodes={row['episodes']:>6}  success={row['success_rate']:.3f}  "
        f"reward={row['episode_reward_mean'] if row['episode_reward_mean'] != '' else float('nan'):>9.2f}  "
        f"updates/s={row['updates_per_s']:>7.1f}  pool={row['pool_episodes']:>4}  "
        f"zone(pool)={row['zone_pool_total']:>6}"
    )


def _resume_config(args: argparse.Namespace) -> RunConfig:
    run_dir = Path(args.resume)
    if args.config or args.out:
        print("error: der run --resume RUN_DIR takes the run's own config and directory; "
              "leave out CONFIG and --out", file=sys.stderr)  # fmt: skip
        raise SystemExit(2)
    if not (run_dir / "config.yaml").is_file():
        print(f"error: --resume: {run_dir} has no config.yaml, so it is not a der run directory",
              file=sys.stderr)  # fmt: skip
        raise SystemExit(2)
    overrides = [*args.set, f"out_dir={run_dir.resolve().parent}", f"run_id={run_dir.name}"]
    try:
        return load_config(str(run_dir / "config.yaml"), overrides)
    except ConfigError as e:
        print(f"error: {e}", file=sys.stderr)
        raise SystemExit(2) from None


def cmd_run(args: argparse.Namespace) -> int:
    if args.resume:
        cfg = _resume_config(args)
    elif not args.config:
        print("error: der run needs a CONFIG (e.g. configs/point-insertion.yaml) or --resume RUN_DIR",
              file=sys.stderr)  # fmt: skip
        return 2
    else:
        cfg = _load(args)
    from shared.preflight import ROLES, PreflightError, check_run

    try:
        findings = check_run(cfg, roles=(*ROLES, "observer"))  # observer: der run's own session
    except PreflightError as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    if args.check:
        print(f"ok: der run {cfg.run_id}: config and checks pass for the pool, {cfg.replay.num_shards} "
              f"shard(s), the learner and an actor of {cfg.actor.workers} worker(s)")  # fmt: skip
        for line in findings:
            print(f"  {line}")
        return 0
    return _train(cfg, args, findings)


def _train(cfg: RunConfig, args: argparse.Namespace, findings: list[str]) -> int:
    from shared.bus import LiveSet, open_session, payload_bytes
    from shared.keys import Keys
    from shared.messages import Done, Progress, decode_message
    from shared.q_range import QRangeWatch
    from shared.stall import StallWatch

    keys = Keys(cfg.run_id)
    print(f"der run {cfg.run_id}: {cfg.replay.num_shards} shards, {cfg.actor.workers} workers, "
          f"DER {'on' if cfg.der.enabled else 'off'}, structure {cfg.replay.structure}")  # fmt: skip
    for line in findings:
        print(f"  {line}")
    print(f"run directory: {cfg.run_dir}")
    # The launcher's session opens first so it holds the hub endpoint for the whole run.
    try:
        session = open_session(cfg.bus, "observer", cfg.run_id)
    except Exception as e:  # zenoh.ZError: an endpoint in use, a bad locator; SecurityError
        print(f"error: bus: cannot open the Zenoh session: {e}", file=sys.stderr)
        return 1
    rows: list[tuple[dict[str, Any], str]] = []  # each progress row and its line
    done: list[Done] = []  # a Done the learner sent (genuine_done), the first one
    heard: list[Done] = []  # every Done heard, checked on the main thread
    changed = threading.Event()
    started_wall = time.time()

    bad_progress = [0]  # progress messages refused: undecodable, or a row the progress line cannot show

    def on_progress(sample: Any) -> None:
        try:
            row = decode_message(payload_bytes(sample), (Progress,)).row
            line = _progress_line(row)  # the fields it shows must be there and numbers
        except (ValueError, TypeError, KeyError):
            bad_progress[0] += 1
            changed.set()
            return
        rows.append((row, line))
        changed.set()

    def on_done(sample: Any) -> None:
        try:
            heard.append(decode_message(payload_bytes(sample), (Done,)))
            changed.set()
        except ValueError:
            pass

    rejected_done = 0

    def check_done() -> None:
        nonlocal rejected_done
        while heard:
            msg = heard.pop(0)
            if genuine_done(cfg, msg, started_wall):
                done.append(msg)
            else:
                rejected_done += 1
                why = "no summary.json of this run with that reason"
                print(
                    f"warning: ignored a Done ({msg.reason[:80]!r}) the learner did not send: {why}",
                    file=sys.stderr,
                )

    subs: list[Any] = [
        session.declare_subscriber(keys.progress, on_progress),
        session.declare_subscriber(keys.done, on_done),
    ]
    roles = {role: LiveSet(session, keys, role) for role in ("pool", "learner", "actor")}
    roles["replay"] = LiveSet.shards(session, keys, cfg.replay.num_shards)
    subs += roles.values()
    launcher = Launcher(cfg, args.log_level, start_timeout_s=args.start_timeout)
    interrupted = failed = False
    stop_requested = threading.Event()

    def on_signal(signum: int, _frame: Any) -> None:
        stop_requested.set()
        changed.set()

    signal.signal(signal.SIGINT, on_signal)
    signal.signal(signal.SIGTERM, on_signal)
    shown = bad_shown = 0
    stall = StallWatch()
    q_watch = QRangeWatch()
    t0 = time.monotonic()
    hard_limit = (cfg.stop.time_s or float("inf")) + 120.0
    try:
        launcher.start(resume=bool(args.resume))
        if args.resume:
            print(f"resuming run {cfg.run_id}: shards and pool restore, the learner resumes", flush=True)
        print(f"starting {len(launcher.procs)} services (logs in {cfg.run_dir / 'logs'})", flush=True)
        up = False
        while not done and not stop_requested.is_set():
            changed.wait(0.25)
            changed.clear()
            check_done()
            if done:
                break
            while shown < len(rows):
                print(rows[shown][1], flush=True)
                for watch in (stall, q_watch):
                    if (warning := watch.observe(rows[shown][0])) is not None:
                        print(f"warning: {warning}", file=sys.stderr, flush=True)
                shown += 1
            if bad_progress[0] > bad_shown:
                bad_shown = bad_progress[0]
                print(f"warning: {bad_shown} progress message(s) refused (undecodable, or a row without the "
                      "numbers of the progress line)", file=sys.stderr)  # fmt: skip
            for event in launcher.check({role: live.members() for role, live in roles.items()}):
                print(f"warning: {event}", file=sys.stderr)
            if not up and launcher.all_started():
                up = True
                print(f"all services up after {time.monotonic() - t0:.1f} s; training starts after "
                      f"{cfg.learner.learning_starts} agent env steps", flush=True)  # fmt: skip
            learner = launcher.procs["learner"]
            if learner.poll() is not None and not done:
                why = launcher.exit_reason("learner")
                print(f"error: the learner exited (code {learner.returncode}): {why}; "
                      f"see {launcher.log_path('learner')}", file=sys.stderr)  # fmt: skip
                failed = True
                break
            if time.monotonic() - t0 > hard_limit:
                print("error: run exceeded its time budget without the learner stopping", file=sys.stderr)
                failed = True
                break
        interrupted = stop_requested.is_set() and not done
        if interrupted:
            print("\ninterrupted: stopping every service (the learner writes a checkpoint)...", flush=True)
    except StartFailure as e:
        print(f"error: {e.name} {e.reason}", file=sys.stderr)
        print(f"  (its log: {e.log}); stopping every service", file=sys.stderr, flush=True)
        failed = True
    finally:
        launcher.stop()
        for s in subs:
            s.undeclare()
        session.close()
    while shown < len(rows):
        print(rows[shown][1])
        shown += 1
    if rejected_done:
        print(
            f"note: ignored {rejected_done} Done message(s) this run's learner did not send", file=sys.stderr
        )
    if failed and not _written_since(cfg.run_dir / "summary.json", started_wall):
        return 1  # no summary of this life: one of an earlier run in the directory would mislead
    code = _print_summary(cfg, interrupted)
    return 1 if failed else code


def _written_since(path: Path, started_wall: float) -> bool:
    try:
        return path.stat().st_mtime >= started_wall - 1.0
    except OSError:
        return False


def genuine_done(cfg: RunConfig, msg: Any, started_wall: float) -> bool:
    """True when a Done message is the learner's: it names this run's directory, and the learner wrote
    that directory's summary.json, with the same reason, since `der run` started (it writes the summary
    before it publishes Done). Anyone on the network can publish a Done; only the learner writes here."""
    if msg.run_dir != str(cfg.run_dir):
        return False
    path = cfg.run_dir / "summary.json"
    try:
        if path.stat().st_mtime < started_wall - 1.0:  # a summary of an earlier life (a resumed run)
            return False
        summary = json.loads(path.read_text())
    except (OSError, ValueError):
        return False
    return isinstance(summary, dict) and summary.get("reason") == msg.reason


def _print_summary(cfg: RunConfig, interrupted: bool) -> int:
    path = cfg.run_dir / "summary.json"
    if not path.is_file():
        print(f"no summary was written; see the logs in {cfg.run_dir / 'logs'}", file=sys.stderr)
        return 1
    s = json.loads(path.read_text())
    print(f"\nrun {s['run_id']} finished: {s['reason']}")
    algorithm = s.get("algorithm", "ddpg")
    print(f"  iterations {s['iterations']}, env steps {s['env_steps']}, episodes {s['episodes']}, "
          f"learner updates {s['learner_updates']} ({algorithm}), {s['time_s']} s")  # fmt: skip
    print(f"  success rate: final {s['final_success_rate']:.3f}, best {s['best_success_rate']:.3f}")
    print(f"  run directory: {cfg.run_dir} (progress.csv, summary.json, checkpoints/, logs/)")
    if str(s["reason"]).startswith(INTEGRITY_STOP):
        return 1
    return 130 if interrupted else 0


# ---- der status ------------------------------------------------------------------------------------
def cmd_status(args: argparse.Namespace) -> int:
    from shared.bus import open_session, payload_bytes
    from shared.certs_cli import security_overrides
    from shared.config import BusConfig, ConfigError, SecurityConfig
    from shared.keys import Keys, alive_any_run
    from shared.messages import Stats, StatsRequest, decode_message
    from shared.security import SecurityError
    from shared.wire import WireError

    sec: dict[str, Any] = {}
    for item in security_overrides(args):
        key, _, value = item.removeprefix("bus.security.").partition("=")
        sec[key] = value == "true" if value in ("true", "false") else value
    try:
        bus = BusConfig(hub=args.hub, connect=args.connect, security=SecurityConfig(**sec))
        # With access control on, the status session's own rules cover every run (der/*/...) or the one asked.
        session = open_session(bus, "observer", args.run_id or "*")
    except (ConfigError, SecurityError, ValueError) as e:
        print(f"error: der status: {e}", file=sys.stderr)
        return 2
    try:
        time.sleep(args.wait)
        key = f"der/{args.run_id}/alive/**" if args.run_id else alive_any_run()
        members: list[tuple[str, str, str]] = []
        refused = 0
        for reply in session.liveliness().get(key, timeout=2.0):
            if reply.ok is None:
                continue
            # Anyone on the network may declare a token: only keys der declares are listed.
            parts = str(reply.ok.key_expr).split("/")
            parsed = None
            with contextlib.suppress(ValueError):  # a run id with key syntax
                parsed = Keys(parts[1]).parse_alive(str(reply.ok.key_expr)) if len(parts) > 1 else None
            if parsed is None:
                refused += 1
            else:
                members.append((parts[1], *parsed))
        if refused:
            print(f"note: ignored {refused} liveliness key(s) der does not declare", file=sys.stderr)
        if not members:
            hint = "" if bus.security.tls else " (services of a run with TLS on answer only with --certs DIR)"
            print("no live der services found" + (f" for run {args.run_id}" if args.run_id else "") + hint)
            return 1
        for run_id in sorted({m[0] for m in members}):
            print(f"run {run_id}")
            for _, role, inst in sorted(m for m in members if m[0] == run_id):
                line = f"  {role:<8} {inst:<12}"
                expected = Keys(run_id).stats(role, inst)
                for reply in session.get(expected, payload=StatsRequest().encode(), timeout=1.0):
                    if reply.ok is None or str(reply.ok.key_expr) != expected:
                        continue
                    try:
                        st = decode_message(payload_bytes(reply.ok), (Stats,))
                        line += "  " + _stats_brief(role, st.data)
                    except (WireError, TypeError, AttributeError) as e:
                        line += f"  (a bad stats reply: {str(e)[:80]})"
                print(line)
        return 0
    finally:
        session.close()


def _stats_brief(role: str, d: dict[str, Any]) -> str:
    """One line of a service's stats (values are shown as they came: this only reads, never computes)."""

    def get(*path: str) -> Any:
        v: Any = d
        for p in path:
            v = v.get(p) if isinstance(v, dict) else None
        return v

    if role == "replay":
        zone = get("shard", "zone_by_source")
        return f"size {get('shard', 'size')}  zone {zone}  rejected {get('rejected') or 0}"
    if role == "pool":
        return (
            f"episodes {get('episodes')}  transitions {get('transitions')}  rejected {get('rejected') or 0}"
        )
    if role == "learner":
        return f"iteration {get('iteration')}  updates {get('updates')}  env_steps {get('env_steps')}"
    if role == "actor":
        return f"workers alive {get('workers_alive')}/{get('workers')}  restarts {get('restarts')}"
    if role == "worker":
        return (
            f"steps {get('steps')}  episodes {get('episodes')}  sent {get('sent')}  acked {get('acked')}"
            f"  weights v{get('weights_version')}"
        )
    return ""


# ---- der config show -------------------------------------------------------------------------------
def cmd_config_show(args: argparse.Namespace) -> int:
    cfg = _load(args)
    sys.stdout.write(config_to_yaml(cfg))
    return 0


def build_parser() -> argparse.ArgumentParser:
    from shared.certs_cli import add_security_flags

    p = argparse.ArgumentParser(
        prog="der", description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    sub = p.add_subparsers(dest="command", required=True)

    run = sub.add_parser("run", help="train on this machine: every service as a local process over Zenoh")
    run.add_argument("config", nargs="?", help="run config YAML, e.g. configs/point-insertion.yaml")
    run.add_argument(
        "--resume", metavar="RUN_DIR",
        help="continue a run from its directory (e.g. runs/20261213-101500-ab12): its config.yaml, the "
        "shards' and pool's checkpoints and logs, the learner's newest checkpoint; --set may change "
        "the stop rules (e.g. --set stop.time_s=1200)",
    )  # fmt: skip
    run.add_argument("--set", action="append", default=[], metavar="KEY=VALUE", help="override a config key")
    run.add_argument("--out", help="parent folder of the run directory (default: runs/)")
    run.add_argument("--log-level", default="INFO", help="log level of the services (their logs: RUN/logs/)")
    run.add_argument(
        "--check", action="store_true",
        help="check the config, the env, the demos and the sizes as the run would, then exit without "
        "starting anything",
    )  # fmt: skip
    run.add_argument(
        "--start-timeout", type=float, default=300.0, metavar="S",
        help="a service that has not started (declared its liveliness token) after S seconds fails the run",
    )  # fmt: skip
    add_security_flags(run)
    run.set_defaults(func=cmd_run)

    st = sub.add_parser("status", help="list the live services of a run (or of every run) and their stats")
    st.add_argument("--run-id", help="only this run")
    st.add_argument("--hub", default="tcp/127.0.0.1:7447", help="Zenoh hub endpoint of the runs")
    st.add_argument("--connect", action="append", default=[], help="extra Zenoh endpoint to connect")
    st.add_argument("--wait", type=float, default=1.0, help="seconds to wait for discovery")
    add_security_flags(st)
    st.set_defaults(func=cmd_status)

    cfgp = sub.add_parser("config", help="configuration tools")
    cfg_sub = cfgp.add_subparsers(dest="config_command", required=True)
    show = cfg_sub.add_parser("show", help="print the resolved config with every default")
    show.add_argument("config", nargs="?", help="config YAML (omit for the defaults)")
    show.add_argument("--set", action="append", default=[], metavar="KEY=VALUE", help="override a config key")
    show.set_defaults(func=cmd_config_show)

    from shared.certs_cli import add_certs_commands
    from shared.demo_cli import add_demo_commands
    from shared.eval_cli import add_eval_command
    from shared.experiment_cli import add_experiment_command
    from shared.plot_cli import add_plot_command
    from shared.render_cli import add_render_command

    add_certs_commands(sub)
    add_demo_commands(sub)
    add_render_command(sub)
    add_experiment_command(sub)
    add_plot_command(sub)
    add_eval_command(sub)
    return p


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    return int(args.func(args) or 0)


if __name__ == "__main__":
    sys.exit(main())
