"""The container group's Docker, offline: an engine (Debian's docker.io and docker-compose, `dockerd` started
by hand when none answers), a base image made with debootstrap (no registry here), a wheelhouse made on the
host (containers cannot reach a package index) and der's image built from the project's Dockerfile with
its build arguments. Then `Compose`: one compose project of compose.yaml under a name of its own.

Everything is kept between runs: the base image by name, the wheelhouse in ~/.cache/der keyed by
pyproject.toml, Docker's layer cache for the image. A first run here took about 5 minutes to get ready.
"""

from __future__ import annotations

import hashlib
import json
import os
import re
import shutil
import subprocess
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

from tests.support.paths import REPO

BASE_IMAGE = "der-base:bookworm"
APT_PACKAGES = ("docker.io", "docker-compose", "debootstrap", "iptables", "ca-certificates")
DEFAULT_MIRROR = "http://deb.debian.org/debian"


class DockerUnavailable(RuntimeError):
    """Docker cannot run here (not root, no apt, no engine); the message says which."""


def _run(
    argv: list[str],
    timeout: float,
    log: Path | None = None,
    env: dict[str, str] | None = None,
    check: bool = True,
    input_bytes: bytes | None = None,
) -> subprocess.CompletedProcess[str]:
    out = subprocess.run(argv, capture_output=True, timeout=timeout, env=env, input=input_bytes)
    text_out, text_err = out.stdout.decode(errors="replace"), out.stderr.decode(errors="replace")
    if log is not None:
        with log.open("a") as f:
            f.write(f"$ {' '.join(argv)}\n{text_out}{text_err}[rc {out.returncode}]\n")
    if check and out.returncode != 0:
        raise RuntimeError(
            f"{' '.join(argv[:4])}... exited {out.returncode}: {(text_err or text_out)[-2000:]}"
        )
    return subprocess.CompletedProcess(argv, out.returncode, text_out, text_err)


def _engine_answers() -> bool:
    if shutil.which("docker") is None:
        return False
    return subprocess.run(["docker", "info"], capture_output=True, timeout=60).returncode == 0


def debian_mirror() -> str:
    """The Debian mirror apt uses here (deb822 or one-line sources), else deb.debian.org."""
    for path in sorted(Path("/etc/apt/sources.list.d").glob("*.sources")):
        m = re.search(r"^URIs:\s*(\S+)", path.read_text(), re.M)
        if m and "security" not in m.group(1):
            return m.group(1)
    lines = Path("/etc/apt/sources.list").read_text() if Path("/etc/apt/sources.list").exists() else ""
    m = re.search(r"^deb\s+(?:\[[^]]*\]\s+)?(\S+)\s+bookworm\s", lines, re.M)
    return m.group(1) if m else DEFAULT_MIRROR


class Docker:
    """An engine that answers `docker info`: the one running here, or a `dockerd` this object started
    (and stops on close)."""

    def __init__(self, log: Path):
        self.log = log
        self.dockerd: subprocess.Popen[bytes] | None = None
        if _engine_answers():
            return
        if os.geteuid() != 0:
            raise DockerUnavailable("Docker is not running and starting it needs root")
        missing = [b for b in ("docker", "docker-compose", "debootstrap") if shutil.which(b) is None]
        if missing:
            if shutil.which("apt-get") is None:
                raise DockerUnavailable(f"{', '.join(missing)} missing and no apt-get to install them")
            env = {**os.environ, "DEBIAN_FRONTEND": "noninteractive"}
            _run(["apt-get", "update", "-qq"], 600, log, env)
            _run(["apt-get", "install", "-y", "-qq", "--no-install-recommends", *APT_PACKAGES], 900, log, env)
        # The package cannot start its own service here (no init): start the engine by hand.
        self.dockerd = subprocess.Popen(
            ["dockerd"], stdout=(log.parent / "dockerd.log").open("ab"), stderr=subprocess.STDOUT
        )
        deadline = time.monotonic() + 60
        while not _engine_answers():
            if self.dockerd.poll() is not None or time.monotonic() > deadline:
                raise DockerUnavailable(f"dockerd did not come up (see {log.parent / 'dockerd.log'})")
            time.sleep(1)

    def close(self) -> None:
        if self.dockerd is not None and self.dockerd.poll() is None:
            self.dockerd.terminate()
            try:
                self.dockerd.wait(30)
            except subprocess.TimeoutExpired:
                self.dockerd.kill()

    def compose_argv(self) -> list[str]:
        """`docker compose` (v2) where the plugin exists, else `docker-compose` (v1, Debian's)."""
        if subprocess.run(["docker", "compose", "version"], capture_output=True, timeout=30).returncode == 0:
            return ["docker", "compose"]
        return ["docker-compose"]

    def image_exists(self, name: str) -> bool:
        return (
            subprocess.run(["docker", "image", "inspect", name], capture_output=True, timeout=30).returncode
            == 0
        )

    def base_image(self, name: str = BASE_IMAGE) -> str:
        """A Debian bookworm image with python3 and venv, made with debootstrap from apt's mirror (once)."""
        if self.image_exists(name):
            return name
        with tempfile.TemporaryDirectory(prefix="der-debootstrap-") as root:
            _run(
                [
                    "debootstrap",
                    "--variant=minbase",
                    "--include=python3,python3-venv,python3-pip,ca-certificates",
                    "bookworm",
                    root,
                    debian_mirror(),
                ],
                900,
                self.log,
            )
            tar = subprocess.Popen(["tar", "-C", root, "-c", "."], stdout=subprocess.PIPE)
            imp = subprocess.run(
                ["docker", "import", "-", name], stdin=tar.stdout, capture_output=True, timeout=600
            )
            tar.wait(600)
            if imp.returncode != 0 or tar.returncode != 0:
                raise RuntimeError(
                    f"docker import {name} failed: {imp.stderr.decode(errors='replace')[-1000:]}"
                )
        return name

    def build(self, tag: str, wheels: Path, base: str) -> str:
        """der's image from the project's Dockerfile, offline: a build context holding what git tracks (and
        untracked files it does not ignore) plus the wheelhouse, and the Dockerfile's build arguments."""
        files = (
            subprocess.run(
                ["git", "ls-files", "-co", "--exclude-standard", "-z"],
                cwd=REPO,
                capture_output=True,
                check=True,
                timeout=60,
            )
            .stdout.decode()
            .split("\0")
        )
        with tempfile.TemporaryDirectory(prefix="der-context-") as ctx:
            for rel in filter(None, files):
                src = REPO / rel
                if src.is_file():
                    (Path(ctx) / rel).parent.mkdir(parents=True, exist_ok=True)
                    shutil.copy2(src, Path(ctx) / rel)
            shutil.copytree(wheels, Path(ctx) / "wheelhouse", copy_function=os.link)
            offline = "--no-index --find-links /wheels"
            _run(
                [
                    "docker",
                    "build",
                    "-q",
                    "--build-arg",
                    f"BASE={base}",
                    "--build-arg",
                    "WHEELHOUSE=wheelhouse",
                    "--build-arg",
                    f"TORCH_PIP_ARGS={offline}",
                    "--build-arg",
                    f"PIP_ARGS={offline}",
                    "-t",
                    tag,
                    ctx,
                ],
                1800,
                self.log,
            )
        return tag


def wheelhouse(cache: Path | None = None) -> Path:
    """torch (CPU), der's dependencies and the build backend as wheels, from this machine's index, kept in
    ~/.cache/der/wheelhouse-<hash of pyproject.toml>."""
    digest = hashlib.sha256((REPO / "pyproject.toml").read_bytes()).hexdigest()[:12]
    root = cache or Path.home() / ".cache" / "der"
    out = root / f"wheelhouse-{digest}"
    if (out / ".complete").exists():
        return out
    out.mkdir(parents=True, exist_ok=True)
    _run(
        [
            sys.executable,
            "-m",
            "pip",
            "download",
            "-q",
            "-d",
            str(out),
            "torch==2.13.0",
            str(REPO),
            "setuptools",
            "wheel",
        ],
        1200,
    )
    (out / ".complete").write_text("pip download finished\n")
    return out


class Compose:
    """One project of compose.yaml (`-p NAME`), its settings in the environment (DER_* variables)."""

    def __init__(self, docker: Docker, project: str, env: dict[str, str], log: Path):
        self.argv = [*docker.compose_argv(), "-f", str(REPO / "compose.yaml"), "-p", project]
        self.project = project
        self.env = {**os.environ, **env}
        self.log = log

    def run(self, *args: str, timeout: float = 300, check: bool = True) -> subprocess.CompletedProcess[str]:
        return _run([*self.argv, *args], timeout, self.log, self.env, check=check)

    def popen(self, *args: str, out: Path) -> subprocess.Popen[bytes]:
        return subprocess.Popen(
            [*self.argv, *args], env=self.env, stdout=out.open("wb"), stderr=subprocess.STDOUT
        )

    def containers(self, all_states: bool = True) -> list[dict[str, Any]]:
        """Every container of the project (any state), as `docker inspect` describes it."""
        ids = subprocess.run(
            [
                "docker",
                "ps",
                "-q",
                *(["-a"] if all_states else []),
                "--filter",
                f"label=com.docker.compose.project={self.project}",
            ],
            capture_output=True,
            text=True,
            timeout=60,
            check=True,
        ).stdout.split()
        if not ids:
            return []
        return json.loads(
            subprocess.run(
                ["docker", "inspect", *ids], capture_output=True, text=True, timeout=60, check=True
            ).stdout
        )

    @staticmethod
    def service_of(c: dict[str, Any]) -> str:
        return c["Config"]["Labels"]["com.docker.compose.service"]

    def exec(self, service: str, index: int, *cmd: str) -> subprocess.CompletedProcess[str]:
        """`compose exec` in one container of a service (index 1.. under --scale), no TTY."""
        return self.run("exec", "-T", "--index", str(index), service, *cmd, timeout=120, check=False)

    def volumes(self) -> list[str]:
        return subprocess.run(
            ["docker", "volume", "ls", "-q", "--filter", f"label=com.docker.compose.project={self.project}"],
            capture_output=True,
            text=True,
            timeout=60,
            check=True,
        ).stdout.split()

    def down(self) -> None:
        self.run("down", "-v", "--remove-orphans", "-t", "20", timeout=300, check=False)
