"""The command line every service shares: its parser, its config from the arguments, and
`service_main`: config, the checks of its role (which the service passes in), then build and serve until
a signal. Exit codes: 0 stopped cleanly, 2 a bad command line, config or check, 1 failed.
"""

from __future__ import annotations

import argparse
import logging
import os
import signal
import sys
import threading
from collections.abc import Callable
from typing import TYPE_CHECKING, Any, NoReturn

from shared.config import ConfigError, RunConfig, load_config
from shared.security.flags import add_security_flags, security_overrides
from shared.service.base import Service

if TYPE_CHECKING:
    from shared.spec import EnvInfo


# ---- CLI support ---------------------------------------------------------------------------------
def base_parser(prog: str, description: str) -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog=prog, description=description)
    p.add_argument("config", nargs="?", help="run config YAML (configs/*.yaml); defaults apply when omitted")
    p.add_argument("--set", action="append", default=[], metavar="KEY=VALUE", help="override a config key")
    p.add_argument("--run-id", help="run id (must match the other services of the run)")
    p.add_argument(
        "--connect", action="append", default=[], metavar="ENDPOINT", help="Zenoh endpoint to connect"
    )
    p.add_argument(
        "--listen", action="append", default=[], metavar="ENDPOINT", help="Zenoh endpoint to listen"
    )
    p.add_argument("--log-level", default="INFO", help="logging level (DEBUG, INFO, WARNING)")
    add_security_flags(p)
    p.add_argument(
        "--check", action="store_true",
        help="validate the command line and config and run the checks of this role (env, demos, sizes), "
        "then exit without starting",
    )  # fmt: skip
    return p


def add_restore_flag(p: argparse.ArgumentParser) -> None:
    p.add_argument(
        "--restore", action="store_true",
        help="resume from this service's state under <out_dir>/<run_id>/state/: the newest checkpoint that "
        "verifies plus the write-ahead log after it (a fresh start when there is none). Without it, "
        "existing state is never overwritten: the service refuses to start",
    )  # fmt: skip


def add_until_done_flag(p: argparse.ArgumentParser) -> None:
    p.add_argument(
        "--until-done", action="store_true",
        help="stop cleanly (exit 0) when the learner announces that the run is over (its stop rule met). "
        "`der run` stops its services itself; use this where nothing else does (compose, several hosts)",
    )  # fmt: skip


def config_from_args(args: argparse.Namespace, generate_run_id: bool = False) -> RunConfig:
    """The run config a command line names: CONFIG, then --certs/--usrpwd, --set, --out and --run-id (each
    where the command has it), then --connect/--listen added to the bus's. Raises ConfigError."""
    overrides = [*security_overrides(args), *args.set]
    if getattr(args, "out", None):
        overrides.append(f"out_dir={args.out}")
    if getattr(args, "run_id", None):
        overrides.append(f"run_id={args.run_id}")
    cfg = load_config(args.config, overrides, generate_run_id=generate_run_id)
    if getattr(args, "connect", None):
        cfg.bus.connect = [*cfg.bus.connect, *args.connect]
    if getattr(args, "listen", None):
        cfg.bus.listen = [*cfg.bus.listen, *args.listen]
    return cfg


def setup_logging(level: str) -> None:
    logging.basicConfig(
        level=getattr(logging, level.upper(), logging.INFO),
        format="%(asctime)s %(levelname)s %(name)s: %(message)s",
        stream=sys.stderr,
    )


def serve_until_signal(service: Service) -> int:
    """Run a service in the main thread until SIGTERM/SIGINT; returns the exit code."""
    stop = threading.Event()

    def _on_signal(signum: int, _frame: Any) -> None:
        service.log.info("received %s, stopping", signal.Signals(signum).name)
        stop.set()

    signal.signal(signal.SIGTERM, _on_signal)
    signal.signal(signal.SIGINT, _on_signal)
    service.run(stop)
    return 0


def fail(prog: str, message: str) -> None:
    """The one line a failed service leaves last on stderr; `der run` shows it (issue 6)."""
    print(f"error: {prog}: {message}", file=sys.stderr, flush=True)


Build = Callable[[RunConfig, argparse.Namespace], Service]
# A role's own checks (services/<role>/checks.py): lines to print, or PreflightError.
RoleChecks = Callable[[RunConfig, "EnvInfo", argparse.Namespace], list[str]]


def run_checks(cfg: RunConfig, role: str, checks: RoleChecks | None, args: argparse.Namespace) -> list[str]:
    """The checks every service runs, with this role's own between the env's and security's."""
    from shared.service.preflight import check_env, check_security, describe_env

    info = check_env(cfg.env)
    own = checks(cfg, info, args) if checks is not None else []
    return [describe_env(cfg, info), *own, *check_security(cfg, (role,))]


def service_main(parser: argparse.ArgumentParser, argv: list[str] | None, role: str, build: Build,
                 checks: RoleChecks | None = None,
                 overrides: Callable[[argparse.Namespace], list[str]] | None = None) -> int:  # fmt: skip
    """The CLI of one service: config, the checks of its role (`checks`, passed in by the service), then
    build and serve.

    `overrides` turns role-specific flags into config overrides (applied after --set). Exit codes: 0
    stopped cleanly, 2 a bad command line, config or check, or a state directory another process holds
    (nothing started), 1 the service failed
    while starting or serving. Either way the last stderr line is `error: PROG: why`.
    """
    from shared.service.base import StartRefused
    from shared.service.persist import StateLocked
    from shared.service.preflight import PreflightError

    args = parser.parse_args(argv)
    if overrides is not None:
        args.set = [*args.set, *overrides(args)]
    setup_logging(args.log_level)
    cfg = cli_config_or_exit(args)
    prog = parser.prog
    try:
        findings = run_checks(cfg, role, checks, args)
    except PreflightError as e:
        fail(prog, str(e))
        return 2
    if args.check:
        print(f"ok: {prog} of run {cfg.run_id}: config and checks pass")
        for line in findings:
            print(f"  {line}")
        return 0
    try:
        service = build(cfg, args)
    except (StateLocked, StartRefused) as e:  # nothing started, as for a bad config
        fail(prog, str(e))
        return 2
    except Exception as e:  # anything that stops it from starting: say why, in one line
        logging.getLogger(f"der.{role}").exception("failed to start")
        fail(prog, f"failed to start: {type(e).__name__}: {e}")
        return 1
    service.until_done = bool(getattr(args, "until_done", False))
    try:
        code = serve_until_signal(service)
    except Exception as e:
        service.log.exception("failed")
        fail(prog, f"{'failed' if service.started else 'failed to start'}: {type(e).__name__}: {e}")
        return 1
    exit_now(code)


def exit_now(code: int) -> NoReturn:
    """End a service that stopped cleanly without the interpreter's teardown. Everything it keeps is
    written and closed by then (checkpoints, logs, acks, its Zenoh session, its workers joined); what
    is left is the final garbage collection over torch's and numba's objects, which took 1.5-5.5 s per
    service here, past der run's stop deadline on a loaded machine, where it was killed."""
    logging.shutdown()
    sys.stdout.flush()
    sys.stderr.flush()
    os._exit(code)


def cli_config_or_exit(args: argparse.Namespace) -> RunConfig:
    try:
        cfg = config_from_args(args)
    except ConfigError as e:
        print(f"error: {e}", file=sys.stderr)
        raise SystemExit(2) from None
    if not cfg.run_id:
        print("error: a run id is required (--run-id NAME or run_id in the config)", file=sys.stderr)
        raise SystemExit(2)
    return cfg
