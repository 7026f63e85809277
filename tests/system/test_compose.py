"""compose.yaml cannot run here (no Docker engine): parse it and run every service command it names
with --check, which validates the command line and the config exactly as the container would."""

from __future__ import annotations

import shlex
import subprocess

import pytest
import yaml

from tests.system.conftest import REPO, script

pytestmark = pytest.mark.system


def _compose() -> dict:
    return yaml.safe_load((REPO / "compose.yaml").read_text())


def test_compose_names_the_four_roles():
    services = _compose()["services"]
    commands = {name: shlex.split(svc["command"])[0] for name, svc in services.items()}
    assert {"der-pool", "der-replay", "der-learner", "der-actor"} <= set(commands.values())
    for svc in services.values():
        assert svc["image"] == "der:latest" and svc["build"] == "."


@pytest.mark.parametrize("name", sorted(_compose()["services"]))
def test_compose_service_command_is_valid(name):
    argv = shlex.split(_compose()["services"][name]["command"])
    out = subprocess.run(
        [script(argv[0]), *argv[1:], "--check"], cwd=REPO, capture_output=True, text=True, timeout=120
    )
    assert out.returncode == 0, out.stdout + out.stderr
    assert out.stdout.startswith("ok:")
