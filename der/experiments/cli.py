"""`der experiment GRID.yaml`: every run of a grid (der/experiments/grid.py), each a `der run` in its own
process, N at a time; finished runs are never rerun, interrupted ones continue with --resume."""

from __future__ import annotations

import argparse
import datetime
import os
import shlex
import signal
import socket
import subprocess
import sys
import time
from pathlib import Path
from typing import Any

from der.experiments.grid import (
    Grid,
    GridError,
    load_grid,
    read_index,
    reusable_run,
    reuse_run,
    run_result,
    run_state,
    write_index,
)
from der.experiments.timing import duration_text, eta_text, may_start, median_run_s, parse_until
from der.run.provenance import code_provenance, read_code
from shared.config import load_config

POLL_S = 0.5


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _der() -> list[str]:
    """How to start `der` with this interpreter (the console script beside it, else the module)."""
    script = Path(sys.executable).parent / "der"
    return [str(script)] if script.is_file() else [sys.executable, "-m", "der.cli"]


def run_command(grid: Grid, name: str, overrides: list[str], resume: bool) -> list[str]:
    """The `der run` of one grid run: a hub port of its own, so runs side by side never share one."""
    hub = f"bus.hub=tcp/127.0.0.1:{_free_port()}"
    if resume:
        return [*_der(), "run", "--resume", str(grid.out / name), "--set", hub]
    cmd = [*_der(), "run", str(grid.base)]
    for s in [*overrides, f"out_dir={grid.out}", f"run_id={name}", hub]:
        cmd += ["--set", s]
    return cmd


def plan(
    grid: Grid, resume: bool, index: dict[str, Any] | None = None
) -> tuple[list[tuple[str, bool]], dict[str, dict[str, Any]], list[str]]:
    """(runs to start as (name, resume?), the index entries of runs already done, runs that block the grid:
    unfinished ones when --resume is not given). A done run keeps the exit code the previous `index`
    (read_index) recorded for it."""
    codes = {
        e.get("name"): e["exit_code"]
        for e in (index or {}).get("runs", [])
        if isinstance(e, dict) and type(e.get("exit_code")) is int
    }
    todo, status, blocked = [], {}, []
    for run in grid.runs:
        state = run_state(grid.out / run.name)
        if state == "done":
            code = {"exit_code": codes[run.name]} if run.name in codes else {}
            status[run.name] = {"status": "done", **code, **run_result(grid.out / run.name)}
        elif state == "absent":
            todo.append((run.name, False))
        elif not resume:
            blocked.append(run.name)
        else:
            todo.append((run.name, state == "resumable"))
    return todo, status, blocked


def _code_note(source: Path) -> str:
    """What a reuse should know about the code that made `source`, when it is not this code."""
    made = read_code(source)
    if not made:
        return "; note: it has no code.json, so the code that made it is not known"
    then, now = made[0].get("commit"), code_provenance().get("commit")
    if then and now and then != now:
        return f"; note: made at commit {str(then)[:10]}, this checkout is {now[:10]}"
    return ""


def take_reusable(grid: Grid, todo: list[tuple[str, bool]], sources: list[Path], dry_run: bool = False
                  ) -> tuple[list[tuple[str, bool]], dict[str, dict[str, Any]]]:  # fmt: skip
    """The runs of `todo` not yet started whose config a done run in `sources` already has are copied from
    there (der.experiments.grid.reusable_run; only said with `dry_run`): (what is left to run, the index
    entries of the copies)."""
    by_name = {r.name: r for r in grid.runs}
    left, status = [], {}
    for name, resume in todo:
        found = None
        if sources and not resume and not (grid.out / name).exists():
            overrides = by_name[name].overrides
            cfg = load_config(str(grid.base), overrides, generate_run_id=False, warn=lambda _: None)
            found = reusable_run(cfg.model_dump(mode="json"), sources)
        if found is None:
            left.append((name, resume))
            continue
        source, harmless = found
        also = f" (differs only in {', '.join(harmless)}, a limit that bound neither run)" if harmless else ""
        print(f"{'would reuse' if dry_run else 'reusing'} {source} as {name}{also}{_code_note(source)}",
              flush=True)  # fmt: skip
        if not dry_run:
            reuse_run(source, grid.out / name, harmless)
            status[name] = {"status": "done", **run_result(grid.out / name)}
    return left, status


def _restart_dir(path: Path) -> None:
    """A run directory with no checkpoint to resume from is kept beside the new run, not deleted."""
    if path.exists():
        k = 1
        while path.with_name(f"{path.name}.unfinished-{k}").exists():
            k += 1
        path.rename(path.with_name(f"{path.name}.unfinished-{k}"))


class GridRunner:
    """Starts the grid's runs N at a time, watches them end, keeps index.json up to date."""

    def __init__(self, grid: Grid, status: dict[str, dict[str, Any]], parallel: int,
                 until: datetime.datetime | None = None):  # fmt: skip
        self.grid, self.status, self.parallel, self.until = grid, status, parallel, until
        self.by_name = {r.name: r for r in grid.runs}
        self.running: dict[str, tuple[subprocess.Popen, float, Any]] = {}
        self.failed = 0
        self.interrupted = False
        self.held = 0  # runs not started because they would not end by `until`

    def done(self) -> int:
        return sum(1 for s in self.status.values() if s["status"] == "done")

    def run(self, todo: list[tuple[str, bool]]) -> None:
        def _on_signal(signum: int, _frame: Any) -> None:
            self.interrupted = True

        old = signal.signal(signal.SIGINT, _on_signal), signal.signal(signal.SIGTERM, _on_signal)
        queue = list(todo)
        try:
            while (queue or self.running) and not self.interrupted:
                while queue and len(self.running) < self.parallel:
                    if not may_start(self.until, datetime.datetime.now(), median_run_s(self.status)):
                        self._hold(len(queue))
                        queue.clear()
                        break
                    self._start(*queue.pop(0))
                time.sleep(POLL_S)
                for name in [n for n, (p, _, _) in self.running.items() if p.poll() is not None]:
                    self._ended(name)
        finally:
            self._stop_all()
            signal.signal(signal.SIGINT, old[0])
            signal.signal(signal.SIGTERM, old[1])

    def _hold(self, left: int) -> None:
        self.held = left
        median = median_run_s(self.status)
        why = f"at the median {duration_text(median)} a run" if median is not None else "it has passed"
        going = f"; the {len(self.running)} going will finish" if self.running else ""
        print(f"--until {self.until:%Y-%m-%d %H:%M}: not starting the {left} run(s) left ({why}){going}",
              flush=True)  # fmt: skip

    def _log(self, name: str) -> Path:
        return self.grid.out / f"{name}.log"

    def _start(self, name: str, resume: bool) -> None:
        g = self.grid
        if not resume:
            _restart_dir(g.out / name)
        g.out.mkdir(parents=True, exist_ok=True)
        log = open(self._log(name), "a")  # noqa: SIM115 - closed when the run ends
        cmd = run_command(g, name, self.by_name[name].overrides, resume)
        proc = subprocess.Popen(cmd, stdout=log, stderr=subprocess.STDOUT, stdin=subprocess.DEVNULL,
                                start_new_session=True)  # fmt: skip
        self.running[name] = (proc, time.monotonic(), log)
        self.status[name] = {"status": "running"}
        write_index(g.out, g, self.status)
        verb = "resuming" if resume else "starting"
        eta = eta_text(self.status, len(g.runs), self.parallel)
        print(f"[{self.done()}/{len(g.runs)} done] {verb} {name} (log {self._log(name)}){eta}", flush=True)

    def _ended(self, name: str) -> None:
        proc, t0, log = self.running.pop(name)
        log.close()
        rc, run_dir = proc.returncode, self.grid.out / name
        result = run_result(run_dir)
        ok = rc == 0 and run_state(run_dir) == "done"
        self.status[name] = {"status": "done" if ok else "failed", "exit_code": rc, **result}
        self.failed += not ok
        write_index(self.grid.out, self.grid, self.status)
        line = f"  {'done' if ok else 'FAILED'}: {name} in {time.monotonic() - t0:.0f} s: "
        line += str(result.get("reason", f"exit code {rc}"))
        if isinstance(result.get("best_success_rate"), float):
            line += f", best success {result['best_success_rate']:.3f}"
        print(line + ("" if ok else f" (see {self._log(name)})"), flush=True)

    def _stop_all(self) -> None:
        """Interrupted: each running der run gets SIGINT (it stops and checkpoints), SIGKILL after 60 s."""
        for proc, _, _ in self.running.values():
            if proc.poll() is None:
                os.killpg(proc.pid, signal.SIGINT)
        deadline = time.monotonic() + 60.0
        for name, (proc, _, log) in self.running.items():
            try:
                proc.wait(timeout=max(deadline - time.monotonic(), 1.0))
            except subprocess.TimeoutExpired:
                os.killpg(proc.pid, signal.SIGKILL)
                proc.wait()
            log.close()
            self.status[name] = {"status": "interrupted", **run_result(self.grid.out / name)}
        self.running.clear()
        write_index(self.grid.out, self.grid, self.status)


def cmd_experiment(args: argparse.Namespace) -> int:
    if args.parallel < 1:
        print(f"error: --parallel: expected >= 1, got {args.parallel}", file=sys.stderr)
        return 2
    try:
        until = parse_until(args.until, datetime.datetime.now()) if args.until else None
    except ValueError as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    try:
        grid = load_grid(args.grid, out=args.out)
        index = read_index(grid.out)  # an unreadable index stops here, before anything is started
    except GridError as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    todo, status, blocked = plan(grid, args.resume, index)
    if args.reuse and not blocked:
        todo, copied = take_reusable(grid, todo, [Path(d) for d in args.reuse], args.dry_run)
        status |= copied
    total = len(grid.runs)
    print(f"grid {grid.path}: {total} runs of {grid.base} ({' x '.join(grid.keys)}) in {grid.out}; "
          f"{len(status)} done, {len(todo)} to run", flush=True)  # fmt: skip
    if blocked:
        names = ", ".join(blocked[:4]) + (", ..." if len(blocked) > 4 else "")
        print(f"error: {len(blocked)} run(s) started earlier did not finish ({names}); pass --resume to "
              "continue them", file=sys.stderr)  # fmt: skip
        return 2
    if args.dry_run:
        by_name = {r.name: r for r in grid.runs}
        for name, resume in todo:
            print(shlex.join(run_command(grid, name, by_name[name].overrides, resume)))
        return 0
    write_index(grid.out, grid, status)
    runner = GridRunner(grid, status, args.parallel, until)
    runner.run(todo)
    print(f"{runner.done()}/{total} runs done, {runner.failed} failed; index {grid.out / 'index.json'}; "
          f"figures and table: der plot {grid.out}", flush=True)  # fmt: skip
    if runner.interrupted:
        print(f"interrupted: continue with der experiment {grid.path} --resume", file=sys.stderr)
        return 130
    if runner.held:
        print(f"{runner.held} run(s) left for later (--until): continue with der experiment {grid.path}",
              flush=True)  # fmt: skip
    return 1 if runner.failed else 0


def add_experiment_command(sub: Any) -> None:
    p = sub.add_parser(
        "experiment",
        help="run a grid of runs (task x structure x DER on/off x seed, or any config key), each a der run",
        description=__doc__ + "\n\n" + (sys.modules["der.experiments.grid"].__doc__ or ""),
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    p.add_argument("grid", help="grid YAML, e.g. configs/experiments/point-insertion-fast.yaml")
    p.add_argument(
        "--parallel", type=int, default=1, metavar="N",
        help="runs at a time (default 1: each der run already uses several processes)",
    )  # fmt: skip
    p.add_argument("--resume", action="store_true",
                   help="continue runs that started and did not finish (from their checkpoints; a run with "
                   "none starts again, its old directory kept as NAME.unfinished-K)")  # fmt: skip
    p.add_argument("--out", help="results directory (default: the grid's out, else runs/experiments/<name>)")
    p.add_argument("--reuse", action="append", default=[], metavar="RESULTS_DIR",
                   help="copy a done run of this other results directory instead of running one with the "
                   "same config (repeatable; see below)")  # fmt: skip
    p.add_argument("--until", metavar="TIME",
                   help="start no run that would not end by TIME (HH:MM, the next such time, or an ISO date "
                   "and time), judged by the median time of the done runs; runs going are never cut: "
                   "continue later with the same command")  # fmt: skip
    p.add_argument("--dry-run", action="store_true", help="print the der run commands and exit")
    p.set_defaults(func=cmd_experiment)
