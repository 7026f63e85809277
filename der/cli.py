"""`der`: run a whole training on this machine, inspect live services, show configs.

der run CONFIG [--set key=value ...] [--out DIR]   start every service here and train (--check: only check)
der status [--run-id ID]                            live services (liveliness) and their stats
der config show CONFIG [--set key=value ...]        the resolved config with every default
der certs init DIR                                  a CA and per-role certificates (--certs DIR turns TLS on)
der router --listen tcp/0.0.0.0:7447                a Zenoh router the services join as clients (many hosts)
"""

from __future__ import annotations

import argparse
import sys

from der.run.train import cmd_run, load_run_config
from der.status import cmd_status
from shared.config import config_to_yaml


# ---- der config show -------------------------------------------------------------------------------
def cmd_config_show(args: argparse.Namespace) -> int:
    cfg = load_run_config(args)
    sys.stdout.write(config_to_yaml(cfg))
    return 0


def build_parser() -> argparse.ArgumentParser:
    from shared.security.flags import add_security_flags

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
        "the stop rules (e.g. --set stop.time_s=1200). A run with no learner checkpoint to resume from is "
        "refused (exit 2) unless --fresh is given",
    )  # fmt: skip
    run.add_argument(
        "--fresh", action="store_true",
        help="with --resume: when no learner checkpoint loads, start the learner afresh (new nets; its "
        "progress.csv and episodes.csv are rewritten) on the shards' and pool's restored data",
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
    st.add_argument(
        "--expect", action="append", default=[], metavar="ROLE[/INSTANCE]",
        help="a health check: exit 0 when a service of ROLE (that instance, if given) holds a live token in "
        "the run, else 1; repeatable, all must be live. Skips the stats (compose.yaml's healthchecks)",
    )  # fmt: skip
    st.add_argument(
        "--as", dest="as_role", default="observer", metavar="ROLE",
        help="the certificate role the status session shows with --certs (default observer); a container "
        "that holds only its own role's certificate checks itself with --as ROLE --run-id ID",
    )  # fmt: skip
    add_security_flags(st)
    st.set_defaults(func=cmd_status)

    cfgp = sub.add_parser("config", help="configuration tools")
    cfg_sub = cfgp.add_subparsers(dest="config_command", required=True)
    show = cfg_sub.add_parser("show", help="print the resolved config with every default")
    show.add_argument("config", nargs="?", help="config YAML (omit for the defaults)")
    show.add_argument("--set", action="append", default=[], metavar="KEY=VALUE", help="override a config key")
    show.set_defaults(func=cmd_config_show)

    from der.certs_cli import add_certs_commands
    from der.demos.cli import add_demo_commands
    from der.evaluate.eval import add_eval_command
    from der.evaluate.render import add_render_command
    from der.experiments.cli import add_experiment_command
    from der.results.cli import add_plot_command
    from der.router import add_router_command

    add_certs_commands(sub)
    add_demo_commands(sub)
    add_render_command(sub)
    add_experiment_command(sub)
    add_plot_command(sub)
    add_eval_command(sub)
    add_router_command(sub)
    return p


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    return int(args.func(args) or 0)


if __name__ == "__main__":
    sys.exit(main())
