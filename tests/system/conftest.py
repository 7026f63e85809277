"""Helpers for whole-run tests: free ports, service processes from their CLIs, bounded waits."""

from __future__ import annotations

import os
import signal
import socket
import subprocess
import sys
import time
from collections.abc import Callable
from pathlib import Path

REPO = Path(__file__).resolve().parents[2]


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def start(args: list[str], log: Path) -> subprocess.Popen:
    """Start a command with its output in `log`, from the repo root, no stdin."""
    f = open(log, "wb")  # noqa: SIM115 - the child owns it
    env = {**os.environ, "PYTHONUNBUFFERED": "1"}
    p = subprocess.Popen(
        args, cwd=REPO, stdout=f, stderr=subprocess.STDOUT, stdin=subprocess.DEVNULL, env=env
    )
    f.close()
    return p


def script(name: str) -> str:
    """A console script of this environment (der, der-replay, ...)."""
    path = Path(sys.executable).parent / name
    assert path.exists(), f"console script {name} is not installed next to {sys.executable}"
    return str(path)


def wait_for(cond: Callable[[], bool], timeout_s: float, what: str, poll_s: float = 0.2) -> None:
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        if cond():
            return
        time.sleep(poll_s)
    raise AssertionError(f"timed out after {timeout_s:g} s waiting for {what}")


def terminate(p: subprocess.Popen, within_s: float = 5.0) -> tuple[int, float]:
    """SIGTERM and wait; returns (exit code, seconds taken). Kills it if it overruns (and says so)."""
    if p.poll() is not None:
        return p.returncode, 0.0
    t0 = time.monotonic()
    p.send_signal(signal.SIGTERM)
    try:
        code = p.wait(timeout=within_s + 5)
    except subprocess.TimeoutExpired:
        p.kill()
        p.wait()
        return -9, time.monotonic() - t0
    return code, time.monotonic() - t0
