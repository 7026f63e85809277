"""`der`: run a whole training on this machine, inspect live services, show configs.

der run CONFIG [--set key=value ...] [--out DIR]   start every service here and train
der status [--run-id ID]                            live services (liveliness) and their stats
der config show CONFIG [--set key=value ...]        the resolved config with every default
"""

from __future__ import annotations

import argparse
import json
import os
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path
from typing import Any

from shared.config import ConfigError, RunConfig, config_to_yaml, load_config

SERVICE_STOP_S = 6.0


def _load(args: argparse.Namespace) -> RunConfig:
    overrides = list(args.set)
    if getattr(args, "out", None):
        overrides.append(f"out_dir={args.out}")
    try:
        return load_config(args.config, overrides)
    except ConfigError as e:
        print(f"error: {e}", file=sys.stderr)
        raise SystemExit(2) from None


# ---- der run ---------------------------------------------------------------------------------------
class Launcher:
    """Starts each service as its own process (the per-service CLIs), watches them, stops them."""

    def __init__(self, cfg: RunConfig, log_level: str):
        self.cfg = cfg
        self.log_level = log_level
        self.run_dir = cfg.run_dir
        self.procs: dict[str, subprocess.Popen] = {}
        self.restarts: dict[str, int] = {}
        self.commands: dict[str, list[str]] = {}

    def service_commands(self, config_path: Path) -> dict[str, list[str]]:
        base = [str(config_path), "--run-id", self.cfg.run_id, "--log-level", self.log_level]
        py = [sys.executable, "-m"]
        cmds = {"pool": [*py, "services.pool", *base]}
        for k in range(self.cfg.replay.num_shards):
            cmds[f"replay-{k}"] = [*py, "services.replay", *base, "--shard-id", str(k)]
        cmds["learner"] = [*py, "services.learner", *base]
        cmds["actor-0"] = [*py, "services.actor", *base, "--actor-id", "0"]
        return cmds

    def start(self) -> None:
        self.run_dir.mkdir(parents=True, exist_ok=True)
        (self.run_dir / "logs").mkdir(exist_ok=True)
        config_path = self.run_dir / "config.yaml"
        config_path.write_text(config_to_yaml(self.cfg))
        self.commands = self.service_commands(config_path)
        for name in self.commands:
            self._spawn(name)

    def _spawn(self, name: str) -> None:
        log = open(self.run_dir / "logs" / f"{name}.log", "ab")  # noqa: SIM115 - owned by the child
        env = {**os.environ, "PYTHONUNBUFFERED": "1"}
        self.procs[name] = subprocess.Popen(
            self.commands[name], stdout=log, stderr=subprocess.STDOUT, stdin=subprocess.DEVNULL, env=env
        )
        log.close()

    def check(self) -> list[str]:
        """Restart services that died (up to 3 times each); returns what happened."""
        events = []
        for name, p in list(self.procs.items()):
            code = p.poll()
            if code is None or name == "learner":
                continue
            n = self.restarts.get(name, 0)
            if n >= 3:
                continue
            self.restarts[name] = n + 1
            events.append(f"{name} exited with code {code}; restarting ({n + 1}/3)")
            self._spawn(name)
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
            deadline = time.monotonic() + SERVICE_STOP_S
            for name in group:
                p = self.procs[name]
                try:
                    p.wait(timeout=max(0.1, deadline - time.monotonic()))
                except subprocess.TimeoutExpired:
                    print(
                        f"warning: {name} did not stop within {SERVICE_STOP_S:g} s; killing it",
                        file=sys.stderr,
                    )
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


def cmd_run(args: argparse.Namespace) -> int:
    cfg = _load(args)
    from shared.bus import open_session, payload_bytes
    from shared.keys import Keys
    from shared.messages import Done, Progress, decode_message
    from shared.spec import run_spec

    try:
        spec = run_spec(cfg)
    except ValueError as e:
        print(f"error: env.id: {e}", file=sys.stderr)
        return 2
    keys = Keys(cfg.run_id)
    print(f"der run {cfg.run_id}: env {cfg.env.id} (obs {spec.obs_dim}, act {spec.act_dim}), "
          f"{cfg.replay.num_shards} shards, {cfg.actor.workers} workers, "
          f"DER {'on' if cfg.der.enabled else 'off'}, "
          f"structure {cfg.replay.structure}")  # fmt: skip
    print(f"run directory: {cfg.run_dir}")
    # The launcher's session opens first so it holds the hub endpoint for the whole run.
    session = open_session(cfg.bus)
    rows: list[dict[str, Any]] = []
    done: list[Done] = []
    changed = threading.Event()

    def on_progress(sample: Any) -> None:
        try:
            rows.append(decode_message(payload_bytes(sample), (Progress,)).row)
            changed.set()
        except ValueError:
            pass

    def on_done(sample: Any) -> None:
        try:
            done.append(decode_message(payload_bytes(sample), (Done,)))
            changed.set()
        except ValueError:
            pass

    subs = [
        session.declare_subscriber(keys.progress, on_progress),
        session.declare_subscriber(keys.done, on_done),
    ]
    launcher = Launcher(cfg, args.log_level)
    interrupted = False
    stop_requested = threading.Event()

    def on_signal(signum: int, _frame: Any) -> None:
        stop_requested.set()
        changed.set()

    signal.signal(signal.SIGINT, on_signal)
    signal.signal(signal.SIGTERM, on_signal)
    shown = 0
    t0 = time.monotonic()
    hard_limit = (cfg.stop.time_s or float("inf")) + 120.0
    try:
        launcher.start()
        print(f"started {len(launcher.procs)} services (logs in {cfg.run_dir / 'logs'}); "
              f"waiting for {cfg.learner.learning_starts} transitions before training")  # fmt: skip
        while not done and not stop_requested.is_set():
            changed.wait(1.0)
            changed.clear()
            while shown < len(rows):
                print(_progress_line(rows[shown]), flush=True)
                shown += 1
            for event in launcher.check():
                print(f"warning: {event}", file=sys.stderr)
            if launcher.procs["learner"].poll() is not None and not done:
                print(f"error: the learner exited (code {launcher.procs['learner'].returncode}); "
                      f"see {cfg.run_dir / 'logs' / 'learner.log'}", file=sys.stderr)  # fmt: skip
                break
            if time.monotonic() - t0 > hard_limit:
                print("error: run exceeded its time budget without the learner stopping", file=sys.stderr)
                break
        interrupted = stop_requested.is_set() and not done
        if interrupted:
            print("\ninterrupted: stopping every service (the learner writes a checkpoint)...", flush=True)
    finally:
        launcher.stop()
        for s in subs:
            s.undeclare()
        session.close()
    while shown < len(rows):
        print(_progress_line(rows[shown]))
        shown += 1
    return _print_summary(cfg, interrupted)


def _print_summary(cfg: RunConfig, interrupted: bool) -> int:
    path = cfg.run_dir / "summary.json"
    if not path.is_file():
        print(f"no summary was written; see the logs in {cfg.run_dir / 'logs'}", file=sys.stderr)
        return 1
    s = json.loads(path.read_text())
    print(f"\nrun {s['run_id']} finished: {s['reason']}")
    print(f"  iterations {s['iterations']}, env steps {s['env_steps']}, episodes {s['episodes']}, "
          f"learner updates {s['learner_updates']}, {s['time_s']} s")  # fmt: skip
    print(f"  success rate: final {s['final_success_rate']:.3f}, best {s['best_success_rate']:.3f}")
    print(f"  run directory: {cfg.run_dir} (progress.csv, summary.json, checkpoints/, logs/)")
    return 130 if interrupted else 0


# ---- der status ------------------------------------------------------------------------------------
def cmd_status(args: argparse.Namespace) -> int:
    from shared.bus import open_session, payload_bytes
    from shared.config import BusConfig
    from shared.keys import alive_any_run
    from shared.messages import Stats, StatsRequest, decode_message

    bus = BusConfig(hub=args.hub, connect=args.connect)
    session = open_session(bus)
    try:
        time.sleep(args.wait)
        key = f"der/{args.run_id}/alive/**" if args.run_id else alive_any_run()
        members: list[tuple[str, str, str]] = []
        for reply in session.liveliness().get(key, timeout=2.0):
            if reply.ok is not None:
                parts = str(reply.ok.key_expr).split("/")
                if len(parts) == 5:
                    members.append((parts[1], parts[3], parts[4]))
        if not members:
            print("no live der services found" + (f" for run {args.run_id}" if args.run_id else ""))
            return 1
        for run_id in sorted({m[0] for m in members}):
            print(f"run {run_id}")
            for _, role, inst in sorted(m for m in members if m[0] == run_id):
                line = f"  {role:<8} {inst:<12}"
                if role != "worker":
                    for reply in session.get(f"der/{run_id}/{role}/{inst}/stats",
                                             payload=StatsRequest().encode(), timeout=1.0):  # fmt: skip
                        if reply.ok is not None:
                            st = decode_message(payload_bytes(reply.ok), (Stats,))
                            line += "  " + _stats_brief(role, st.data)
                print(line)
        return 0
    finally:
        session.close()


def _stats_brief(role: str, d: dict[str, Any]) -> str:
    if role == "replay":
        sh = d.get("shard", {})
        return f"size {sh.get('size')}  zone {sh.get('zone_by_source')}  rejected {d.get('rejected', 0)}"
    if role == "pool":
        return (
            f"episodes {d.get('episodes')}  transitions {d.get('transitions')}"
            f"  rejected {d.get('rejected', 0)}"
        )
    if role == "learner":
        return f"iteration {d.get('iteration')}  updates {d.get('updates')}  env_steps {d.get('env_steps')}"
    if role == "actor":
        return f"workers alive {d.get('workers_alive')}/{d.get('workers')}  restarts {d.get('restarts')}"
    return ""


# ---- der config show -------------------------------------------------------------------------------
def cmd_config_show(args: argparse.Namespace) -> int:
    cfg = _load(args)
    sys.stdout.write(config_to_yaml(cfg))
    return 0


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        prog="der", description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    sub = p.add_subparsers(dest="command", required=True)

    run = sub.add_parser("run", help="train on this machine: every service as a local process over Zenoh")
    run.add_argument("config", help="run config YAML, e.g. configs/point-insertion.yaml")
    run.add_argument("--set", action="append", default=[], metavar="KEY=VALUE", help="override a config key")
    run.add_argument("--out", help="parent folder of the run directory (default: runs/)")
    run.add_argument("--log-level", default="INFO", help="log level of the services (their logs: RUN/logs/)")
    run.set_defaults(func=cmd_run)

    st = sub.add_parser("status", help="list the live services of a run (or of every run) and their stats")
    st.add_argument("--run-id", help="only this run")
    st.add_argument("--hub", default="tcp/127.0.0.1:7447", help="Zenoh hub endpoint of the runs")
    st.add_argument("--connect", action="append", default=[], help="extra Zenoh endpoint to connect")
    st.add_argument("--wait", type=float, default=1.0, help="seconds to wait for discovery")
    st.set_defaults(func=cmd_status)

    cfgp = sub.add_parser("config", help="configuration tools")
    cfg_sub = cfgp.add_subparsers(dest="config_command", required=True)
    show = cfg_sub.add_parser("show", help="print the resolved config with every default")
    show.add_argument("config", nargs="?", help="config YAML (omit for the defaults)")
    show.add_argument("--set", action="append", default=[], metavar="KEY=VALUE", help="override a config key")
    show.set_defaults(func=cmd_config_show)

    from shared.demo_cli import add_demo_commands
    from shared.render_cli import add_render_command

    add_demo_commands(sub)
    add_render_command(sub)
    return p


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    return int(args.func(args) or 0)


if __name__ == "__main__":
    sys.exit(main())
