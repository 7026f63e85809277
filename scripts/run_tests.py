"""`make test`: the unit group and the integration + system + multihost group, side by side.

    python scripts/run_tests.py [--workers auto] [--serial] [-- PYTEST_ARGS...]

The integration, system and multihost tests run one at a time (they start Zenoh sessions and whole runs
of their own, the multihost ones across network namespaces) and leave part of the CPU idle while runs
start, stop and wait; the unit group is pure CPU work. So
the unit group runs beside them at the lowest CPU priority there is (Linux SCHED_IDLE: it gets a core
only when no other process wants it; elsewhere nice 19), on every core (pytest-xdist), and the runs of
the other group keep the CPU they had when they ran alone. The integration group prints as it goes; the
unit group's report is kept in .pytest-logs/unit.log and printed when both are done. `--serial` runs the
groups one after the other, as before.

Exit status: 0 when both groups pass; otherwise the first non-zero status (pytest's 5, "no tests
collected", fails too).
"""

from __future__ import annotations

import argparse
import os
import subprocess
import sys
import time
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
LOGS = REPO / ".pytest-logs"


def lowest_priority() -> None:
    """In the child before exec: SCHED_IDLE where the OS has it, else nice 19 (the children inherit it)."""
    try:
        os.sched_setscheduler(0, os.SCHED_IDLE, os.sched_param(0))
    except (AttributeError, OSError):
        os.nice(19)


def groups(workers: str, extra: list[str]) -> tuple[list[str], list[str]]:
    py = [sys.executable, "-m", "pytest", "-q"]
    unit = [*py, "-m", "unit", "-n", workers, "--durations=15", *extra]
    runs = [*py, "-m", "integration or system or multihost", "--durations=25", *extra]
    return unit, runs


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--workers", default="auto", help="pytest-xdist workers of the unit group (default auto)")
    ap.add_argument("--serial", action="store_true", help="run the unit group first, then the other")
    ap.add_argument(
        "--unit-log", type=Path, default=LOGS / "unit.log", help="where the unit group's report goes"
    )
    ap.add_argument("pytest_args", nargs=argparse.REMAINDER, help="after --: passed to both pytest calls")
    args = ap.parse_args(argv)
    extra = [a for a in args.pytest_args if a != "--"]
    unit_cmd, runs_cmd = groups(args.workers, extra)
    t0 = time.monotonic()
    if args.serial:
        print("== unit group", flush=True)
        unit_rc = subprocess.call(unit_cmd, cwd=REPO)
        print("== integration, system and multihost group", flush=True)
        runs_rc = subprocess.call(runs_cmd, cwd=REPO)
    else:
        log_path = args.unit_log.resolve()
        log_path.parent.mkdir(parents=True, exist_ok=True)
        print(
            f"== unit group: running beside the integration, system and multihost group at the lowest CPU "
            f"priority; its report ({_shown(log_path)}) follows theirs",
            flush=True,
        )
        print("== integration, system and multihost group", flush=True)
        with open(log_path, "wb") as log:
            unit = subprocess.Popen(
                unit_cmd, cwd=REPO, stdout=log, stderr=subprocess.STDOUT, stdin=subprocess.DEVNULL,
                preexec_fn=lowest_priority,
            )  # fmt: skip
            try:
                runs_rc = subprocess.call(runs_cmd, cwd=REPO)
                t_runs = time.monotonic() - t0
                if unit.poll() is None:
                    print("== waiting for the unit group to finish", flush=True)
                unit_rc = unit.wait()
            finally:
                if unit.poll() is None:
                    unit.terminate()
                    unit.wait()
        print(f"== unit group ({_shown(log_path)})", flush=True)
        sys.stdout.write(log_path.read_text(errors="replace"))
        print(f"== the integration, system and multihost group ended after {t_runs:.0f} s", flush=True)
    total = time.monotonic() - t0
    print(f"== unit: exit {unit_rc}; integration, system and multihost: exit {runs_rc}; {total:.0f} s",
          flush=True)  # fmt: skip
    return overall_status({"unit": unit_rc, "integration, system and multihost": runs_rc})


def _shown(path: Path) -> str:
    return str(path.relative_to(REPO)) if path.is_relative_to(REPO) else str(path)


def overall_status(statuses: dict[str, int]) -> int:
    """0 when every group exited 0, else the first group's non-zero status; names each failed group."""
    for name, rc in statuses.items():
        if rc != 0:
            why = ": no tests collected" if rc == 5 else ""
            print(f"the {name} group failed (pytest exit {rc}{why})", file=sys.stderr)
    return next((rc for rc in statuses.values() if rc != 0), 0)


if __name__ == "__main__":
    sys.exit(main())
