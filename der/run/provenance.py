"""What code made a run: der's version, the git commit of the checkout it ran from (and whether that
checkout had uncommitted changes), the versions of the libraries that decide the numbers, and the machine.
`der run` appends one entry per start (the first and each --resume) to the run directory's code.json, so a
result can be traced to the code that made it, and `der experiment --reuse` can say when a reused run was
made by other code."""

from __future__ import annotations

import importlib.metadata
import json
import platform
import subprocess
import time
from pathlib import Path
from typing import Any

CODE_FILE = "code.json"
ROOT = Path(__file__).resolve().parents[1]
LIBRARIES = ("torch", "numpy", "pybullet", "eclipse-zenoh", "gymnasium")


def _git(root: Path, *args: str) -> str | None:
    try:
        out = subprocess.run(["git", "-C", str(root), *args], capture_output=True, text=True, timeout=10,
                             stdin=subprocess.DEVNULL)  # fmt: skip
    except (OSError, subprocess.SubprocessError):
        return None
    return out.stdout.strip() if out.returncode == 0 else None


def _version(name: str) -> str | None:
    try:
        return importlib.metadata.version(name)
    except importlib.metadata.PackageNotFoundError:
        return None


def _cpu() -> str:
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return platform.processor() or platform.machine()


def code_provenance(root: Path = ROOT) -> dict[str, Any]:
    """der's version; `commit` and `dirty` (tracked files changed) of the git checkout at `root`, None
    for both outside one (an installed wheel, a container); library versions; python, platform, CPU."""
    commit = _git(root, "rev-parse", "HEAD")
    status = _git(root, "status", "--porcelain", "--untracked-files=no") if commit else None
    return {
        "der": _version("der"),
        "commit": commit,
        "dirty": None if status is None else bool(status),
        "libraries": {name: _version(name) for name in LIBRARIES},
        "python": platform.python_version(),
        "platform": platform.platform(),
        "cpu": _cpu(),
    }


def read_code(run_dir: Path) -> list[dict[str, Any]]:
    """The entries of a run directory's code.json (oldest first); [] when it has none or it is unreadable."""
    try:
        data = json.loads((run_dir / CODE_FILE).read_text())
    except (OSError, ValueError):
        return []
    return [e for e in data if isinstance(e, dict)] if isinstance(data, list) else []


def record_code(run_dir: Path, resumed: bool, root: Path = ROOT) -> dict[str, Any]:
    """Append this start's code_provenance (with the time and whether it resumed) to run_dir/code.json."""
    entry = {"started": time.strftime("%Y-%m-%dT%H:%M:%S%z"), "resumed": resumed, **code_provenance(root)}
    path = run_dir / CODE_FILE
    tmp = path.with_name(CODE_FILE + ".tmp")
    tmp.write_text(json.dumps([*read_code(run_dir), entry], indent=1) + "\n")
    tmp.replace(path)
    return entry
