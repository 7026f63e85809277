"""`der run`: the checks, then the services started here, then the run observed until it ends: one
progress line per learner iteration, warnings for a stalled run or a critic out of range, and the
summary when it stops (the target reached, the budget spent, a signal, or a service that failed).
"""

from __future__ import annotations

import argparse
import json
import signal
import sys
import threading
import time
from pathlib import Path
from typing import Any

from der.run.launcher import Launcher, StartFailure
from shared.config import INTEGRITY_STOP, NO_SHARD_STOP, ConfigError, RunConfig, load_config


def load_run_config(args: argparse.Namespace) -> RunConfig:
    """The config of `der run` and `der config show` (a run id made up when none is given); a bad one
    ends the command with exit 2 and the reason."""
    from shared.service.cli import config_from_args

    try:
        return config_from_args(args, generate_run_id=True)
    except ConfigError as e:
        print(f"error: {e}", file=sys.stderr)
        raise SystemExit(2) from None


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
    if not args.fresh and not any((run_dir / "checkpoints").glob("*.pt")):
        print(f"error: --resume: {run_dir} has no learner checkpoint (checkpoints/*.pt) to resume from; "
              "pass --fresh to start its learner afresh", file=sys.stderr)  # fmt: skip
        raise SystemExit(2)
    overrides = [*args.set, f"out_dir={run_dir.resolve().parent}", f"run_id={run_dir.name}"]
    try:
        return load_config(str(run_dir / "config.yaml"), overrides)
    except ConfigError as e:
        print(f"error: {e}", file=sys.stderr)
        raise SystemExit(2) from None


def cmd_run(args: argparse.Namespace) -> int:
    if args.fresh and not args.resume:
        print("error: --fresh goes with --resume RUN_DIR (a run without --resume starts afresh anyway)",
              file=sys.stderr)  # fmt: skip
        return 2
    if args.resume:
        cfg = _resume_config(args)
    elif not args.config:
        print("error: der run needs a CONFIG (e.g. configs/point-insertion.yaml) or --resume RUN_DIR",
              file=sys.stderr)  # fmt: skip
        return 2
    else:
        cfg = load_run_config(args)
    from der.run.preflight import ROLES, check_run
    from shared.service.preflight import PreflightError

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
    from der.run.health import HEALTH_POLL_S, HealthWatch, StatsPoller
    from der.run.stall import StallWatch
    from services.learner.q_range import QRangeWatch
    from shared.bus.liveness import LiveSet
    from shared.bus.session import open_session, payload_bytes
    from shared.protocol.keys import Keys
    from shared.protocol.messages import Done, Progress, decode_message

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
    health = HealthWatch(cfg.stop.weights_refused_s, cfg.stop.warn_rejected)
    poller = StatsPoller(session, cfg.run_id, cfg.bus.max_payload_bytes)
    next_poll = time.monotonic() + HEALTH_POLL_S
    t0 = time.monotonic()
    hard_limit = (cfg.stop.time_s or float("inf")) + 120.0
    try:
        launcher.start(resume=bool(args.resume), fresh=bool(args.fresh))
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
            now = time.monotonic()
            if now >= next_poll and up:
                next_poll = now + HEALTH_POLL_S
                poller.ask()
            if (polled := poller.take()) is not None:
                fatal = None
                for finding in health.observe(*polled):
                    print(f"{'error' if finding.fatal else 'warning'}: {finding.text}", file=sys.stderr,
                          flush=True)  # fmt: skip
                    fatal = fatal or (finding.text if finding.fatal else None)
                if fatal is not None:
                    print("error: stopping the run: it can no longer learn", file=sys.stderr, flush=True)
                    failed = True
                    break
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


def success_line(s: dict[str, Any]) -> str:
    """The summary's success rates, over the iterations that count (stop.min_episodes episodes or more;
    a summary of an older run has no count, and its rates are shown as they are)."""
    counted, least = s.get("success_iterations"), s.get("min_episodes")
    if counted == 0:
        return f"  success rate: not measured (no iteration had stop.min_episodes={least} episodes)"
    over = f" (the {counted} iterations of {least}+ episodes)" if counted is not None else ""
    return f"  success rate{over}: final {s['final_success_rate']:.3f}, best {s['best_success_rate']:.3f}"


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
    print(success_line(s))
    print(f"  run directory: {cfg.run_dir} (progress.csv, summary.json, checkpoints/, logs/)")
    if str(s["reason"]).startswith((INTEGRITY_STOP, NO_SHARD_STOP)):  # the run could not go on
        return 1
    return 130 if interrupted else 0
