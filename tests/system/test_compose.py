"""compose.yaml cannot run here (no Docker engine): parse it and run every service command it names
with --check, which validates the command line, the config and the certificates exactly as the container
would, in a folder laid out like the image's /app (configs/, demos/, and runs/ as the volume), after the
one-shot certs service has made the certificates there."""

from __future__ import annotations

import shlex
import subprocess
from pathlib import Path

import pytest
import yaml

from tests.support.paths import REPO
from tests.support.processes import script

pytestmark = pytest.mark.system


def _compose() -> dict:
    return yaml.safe_load((REPO / "compose.yaml").read_text())


ROLES = ("der-pool", "der-replay", "der-learner", "der-actor")


def test_compose_names_the_four_roles_and_turns_security_on():
    services = _compose()["services"]
    commands = {name: shlex.split(svc["command"]) for name, svc in services.items()}
    assert set(ROLES) <= {argv[0] for argv in commands.values()}
    for svc in services.values():
        assert svc["image"] == "der:latest" and svc["build"] == "."
    for name, argv in commands.items():
        if argv[0] in ROLES:  # mutual TLS, and no plain tcp/ endpoint anywhere
            assert "--certs" in argv and not any(a.startswith("tcp/") for a in argv), name
    assert services["pool"]["depends_on"]["certs"]["condition"] == "service_completed_successfully"


@pytest.fixture(scope="module")
def app_dir(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """/app as the image has it, with the certs service already run in it."""
    app = tmp_path_factory.mktemp("app")
    for name in ("configs", "demos"):
        (app / name).symlink_to(REPO / name)
    argv = shlex.split(_compose()["services"]["certs"]["command"])
    for _ in range(2):  # a restarted stack runs it again: it keeps what it made
        out = subprocess.run(
            [script(argv[0]), *argv[1:]], cwd=app, capture_output=True, text=True, timeout=60
        )
        assert out.returncode == 0, out.stdout + out.stderr
    return app


@pytest.mark.parametrize("name", sorted(n for n, s in _compose()["services"].items() if n != "certs"))
def test_compose_service_command_is_valid(name, app_dir):
    argv = shlex.split(_compose()["services"][name]["command"])
    out = subprocess.run(
        [script(argv[0]), *argv[1:], "--check"], cwd=app_dir, capture_output=True, text=True, timeout=120
    )
    assert out.returncode == 0, out.stdout + out.stderr
    assert out.stdout.startswith("ok:")
    assert "security: mutual TLS, access control (certificates in runs/certs)" in out.stdout
