"""Every command line in the README's `sh` blocks runs as written (issue 6), in README order, from a
copy of the repository's configs, demos and examples: training budgets are shortened with --set (one
short iteration, an own hub port), a teleoperation window runs on SDL's dummy display and is quit at
once, `der status` looks at a run started for it, and the per-service CLIs of one block run together
as one run. (The Docker section's blocks are `bash`, not `sh`: the container group runs its compose
command, tests/container/.)"""

from __future__ import annotations

import json
import os
import re
import shlex
import shutil
import signal
import subprocess
import time
from pathlib import Path

import pytest

from tests.support.paths import REPO
from tests.support.processes import script, terminate
from tests.support.waiting import free_port, wait_for

pytestmark = pytest.mark.system

SERVICE_CLIS = ("der-pool", "der-replay", "der-learner", "der-actor")
SHORT = [
    "--set",
    "stop.iterations=1",
    "--set",
    "stop.success_rate=null",
    "--set",
    "learner.min_iter_time_s=1",
    "--set",
    "learner.learning_starts=300",
]


def readme_blocks() -> list[list[str]]:
    """The command lines of each ```sh block, in order."""
    text = (REPO / "README.md").read_text()
    blocks = [b.strip().splitlines() for b in re.findall(r"^```sh\n(.*?)^```", text, re.S | re.M)]
    return [[ln.strip() for ln in b if ln.strip() and not ln.strip().startswith("#")] for b in blocks]


def test_readme_blocks_hold_only_der_commands():
    blocks = readme_blocks()
    assert len(blocks) >= 5
    for line in (ln for b in blocks for ln in b):
        assert shlex.split(line)[0] in ("der", *SERVICE_CLIS), f"not a der command: {line}"
    # Every subcommand in the Commands table has at least one runnable example.
    shown = {tuple(shlex.split(ln)[:2]) for b in blocks for ln in b}
    for sub in ("run", "status", "config", "demo", "render"):
        assert ("der", sub) in shown, sub
    assert {shlex.split(ln)[0] for b in blocks for ln in b} >= set(SERVICE_CLIS)


class Runner:
    def __init__(self, workdir: Path, env: dict[str, str]):
        self.workdir, self.env = workdir, env
        self.failures: list[str] = []

    def start(self, argv: list[str], log: Path) -> subprocess.Popen:
        with open(log, "wb") as f:
            return subprocess.Popen(
                [script(argv[0]), *argv[1:]],
                cwd=self.workdir,
                env=self.env,
                stdout=f,
                stderr=subprocess.STDOUT,
                stdin=subprocess.DEVNULL,
            )

    def run(self, argv: list[str], timeout: float = 300) -> subprocess.CompletedProcess:
        return subprocess.run(
            [script(argv[0]), *argv[1:]],
            cwd=self.workdir,
            env=self.env,
            capture_output=True,
            text=True,
            timeout=timeout,
            stdin=subprocess.DEVNULL,
        )

    def expect(self, line: str, out: subprocess.CompletedProcess, ok: bool) -> None:
        if not ok:
            self.failures.append(
                f"$ {line}\n(exit {out.returncode})\n{out.stdout[-2000:]}\n{out.stderr[-2000:]}"
            )

    def command(self, line: str) -> None:
        argv = shlex.split(line)
        hub = ["--set", f"bus.hub=tcp/127.0.0.1:{free_port()}"]
        if argv[:2] == ["der", "run"] and "--check" not in argv:
            out = self.run([*argv, *hub, *SHORT])
            self.expect(line, out, out.returncode == 0 and "finished" in out.stdout)
        elif argv[:2] == ["der", "status"]:
            self.status(line, argv)
        elif argv[:3] == ["der", "demo", "record"] and "--policy" not in argv:
            quit_script = self.workdir / "quit.json"
            quit_script.write_text(json.dumps(["quit"]))
            out = self.run([*argv, "--input-script", str(quit_script)])
            self.expect(line, out, out.returncode in (0, 1) and "quit" in out.stdout)
        else:
            out = self.run(argv)
            self.expect(line, out, out.returncode == 0)

    def status(self, line: str, argv: list[str]) -> None:
        """`der status` against a run started for it."""
        port = free_port()
        log = self.workdir / "status-run.log"
        hub = f"bus.hub=tcp/127.0.0.1:{port}"
        run = self.start(
            [
                "der",
                "run",
                "configs/point-insertion.yaml",
                "--set",
                hub,
                "--set",
                "stop.time_s=90",
                "--out",
                "status-runs",
            ],
            log,
        )
        try:
            out = None
            deadline = time.monotonic() + 90
            while time.monotonic() < deadline:
                out = self.run([*argv, "--hub", f"tcp/127.0.0.1:{port}"], timeout=60)
                if out.returncode == 0 and "learner" in out.stdout and "worker" in out.stdout:
                    break
                time.sleep(1.0)
            self.expect(line, out, out is not None and out.returncode == 0 and "learner" in out.stdout)
        finally:
            run.send_signal(signal.SIGINT)
            try:
                run.wait(timeout=30)
            except subprocess.TimeoutExpired:
                run.kill()

    def services(self, lines: list[str]) -> None:
        """The per-service CLIs of one block, started together: one run, ended by the learner."""
        common = [
            "--set",
            f"bus.hub=tcp/127.0.0.1:{free_port()}",
            "--set",
            f"out_dir={self.workdir / 'runs'}",
            *SHORT,
        ]
        procs = {}
        try:
            for i, line in enumerate(lines):
                argv = shlex.split(line)
                procs[line] = self.start([*argv, *common], self.workdir / f"service-{i}.log")
            learner = next(p for ln, p in procs.items() if ln.startswith("der-learner"))
            wait_for(lambda: learner.poll() is not None, 180, "the learner to end the run")
            codes = {
                ln: (p.returncode if p.poll() is not None else terminate(p)[0]) for ln, p in procs.items()
            }
        finally:
            for p in procs.values():
                terminate(p)
        for i, (line, code) in enumerate(codes.items()):
            if code != 0:
                log = (self.workdir / f"service-{i}.log").read_text()[-2000:]
                self.failures.append(f"$ {line}\n(exit {code})\n{log}")


def test_every_readme_command_runs_as_written(tmp_path):
    workdir = tmp_path / "repo"
    for name in ("configs", "demos", "examples"):
        shutil.copytree(REPO / name, workdir / name)
    env = {
        **os.environ,
        "PYTHONUNBUFFERED": "1",
        "SDL_VIDEODRIVER": "dummy",
        "MINARI_DATASETS_PATH": str(tmp_path / "minari"),
    }
    runner = Runner(workdir, env)
    count = 0
    for block in readme_blocks():
        services = [ln for ln in block if shlex.split(ln)[0] in SERVICE_CLIS]
        if services:
            runner.services(services)
            count += len(services)
        for line in block:
            if line not in services:
                runner.command(line)
                count += 1
    assert count >= 20, f"only {count} README commands found"
    assert not runner.failures, "README commands failed:\n\n" + "\n\n".join(runner.failures)
