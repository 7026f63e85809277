"""compose.yaml without Docker (the container group, tests/container/, runs it for real): its settings
interpolated as compose does, its shape (one role's certificate per container, read-only; the CA only in
the certs step; every service but the learner ends with the run), the certs step's script run as the
container would run it, and every service command it names run with --check in a folder laid out like that
container's /app: configs/, demos/, runs/ and certs/ holding only its role's files."""

from __future__ import annotations

import re
import shlex
import subprocess
import time
from pathlib import Path
from typing import Any

import pytest
import yaml

from tests.support.paths import REPO
from tests.support.processes import script

pytestmark = pytest.mark.system

ROLES = {"der-pool": "pool", "der-replay": "replay", "der-learner": "learner", "der-actor": "actor"}
_VAR = re.compile(r"\$\$|\$\{([A-Z_][A-Z0-9_]*)(?::-([^}]*))?\}")


def _interpolate(value: Any, env: dict[str, str]) -> Any:
    """Compose's variable substitution: ${VAR}, ${VAR:-default} (also when VAR is empty) and $$ for $."""
    if isinstance(value, str):
        return _VAR.sub(
            lambda m: "$" if m.group(0) == "$$" else (env.get(m.group(1)) or m.group(2) or ""), value
        )
    if isinstance(value, list):
        return [_interpolate(v, env) for v in value]
    if isinstance(value, dict):
        return {k: _interpolate(v, env) for k, v in value.items()}
    return value


def _services(env: dict[str, str] | None = None) -> dict[str, Any]:
    return _interpolate(yaml.safe_load((REPO / "compose.yaml").read_text()), env or {})["services"]


def _argv(svc: dict[str, Any]) -> list[str]:
    return shlex.split(svc["command"]) if isinstance(svc["command"], str) else list(svc["command"])


def _role_services() -> dict[str, dict[str, Any]]:
    return {name: svc for name, svc in _services().items() if _argv(svc)[0] in ROLES}


def test_compose_names_the_four_roles_and_turns_security_on():
    services = _role_services()
    assert set(ROLES) == {_argv(s)[0] for s in services.values()}
    for name, svc in _services().items():
        assert svc["image"] == "der:latest" and svc["build"] == ".", name
    for name, svc in services.items():  # mutual TLS, and no plain tcp/ endpoint anywhere
        argv = _argv(svc)
        assert "--certs" in argv and not any(a.startswith("tcp/") for a in argv), name
    assert services["pool"]["depends_on"]["certs"]["condition"] == "service_healthy"


def test_each_container_mounts_only_its_roles_certificate_read_only_and_the_ca_stays_in_the_certs_step():
    services = _services()
    for name, svc in _role_services().items():
        role = ROLES[_argv(svc)[0]]
        argv = _argv(svc)
        assert argv[argv.index("--certs") + 1] == "certs", name
        certs = [v for v in svc["volumes"] if v.split(":")[1] == "/app/certs"]
        assert certs == [f"{role}-cert:/app/certs:ro"], name
        assert not any(
            v.split(":")[0] in ("ca", *(f"{r}-cert" for r in ROLES.values() if r != role))
            for v in svc["volumes"]
        ), name
    certs = services["certs"]
    assert "ca:/certs/ca" in certs["volumes"] and certs["network_mode"] == "none"


def test_every_service_but_the_learner_ends_with_the_run_and_checks_its_own_liveliness():
    for name, svc in _role_services().items():
        argv, role = _argv(svc), ROLES[_argv(svc)[0]]
        assert ("--until-done" in argv) == (role != "learner"), name
        assert svc["restart"] == "on-failure", name
        health = " ".join(svc["healthcheck"]["test"][1:])
        assert f"--as {role} --expect {role}" in health and "--certs certs" in health, name
    actor = _argv(_services()["actor"])
    assert actor[actor.index("--actor-id") + 1] == "auto"  # --scale: one actor id per container


def test_settings_come_from_the_documented_environment_variables():
    env = {
        "DER_CONFIG": "configs/x.yaml",
        "DER_RUN_ID": "r7",
        "DER_WORKERS": "3",
        "DER_ARGS": "--set seed=4",
        "DER_IMAGE": "der:mine",
    }
    services = _services(env)
    documented = (REPO / "compose.yaml").read_text()
    for var in env:
        assert f"#   {var}" in documented, var
    for name, svc in services.items():
        assert svc["image"] == "der:mine"
        if name == "certs":
            continue
        argv = _argv(svc)
        assert argv[1] == "configs/x.yaml" and argv[argv.index("--run-id") + 1] == "r7", name
        assert argv[-2:] == ["--set", "seed=4"], name
    actor = _argv(services["actor"])
    assert actor[actor.index("--workers") + 1] == "3"


# ---- the certs step and each service's --check, laid out as the containers have them -----------------
def _certs_script(root: Path) -> str:
    """The certs step's shell script with the container's absolute paths moved under `root`."""
    text = _services()["certs"]["command"][0]
    return text.replace("/certs", str(root / "certs")).replace("/tmp/ready", str(root / "ready"))


@pytest.fixture(scope="module")
def certs_step(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """The certs step run as its container runs it: the CA in certs/ca, each role's files in certs/<role>;
    it turns ready, then waits for the learner's summary. Returns the folder standing for its /."""
    root = tmp_path_factory.mktemp("certs-step")
    (root / "app" / "runs").mkdir(parents=True)
    for role in ("ca", *ROLES.values()):
        (root / "certs" / role).mkdir(parents=True)
    bindir = Path(script("der")).parent
    env = {"PATH": f"{bindir}:/usr/bin:/bin"}
    for _ in range(2):  # a restarted stack runs it again: it keeps what it made
        proc = subprocess.Popen(
            ["sh", "-c", _certs_script(root)],
            cwd=root / "app",
            env=env,
            stdout=subprocess.PIPE,
            stderr=subprocess.STDOUT,
        )
        deadline = time.monotonic() + 90
        while not (root / "ready").exists():
            assert proc.poll() is None, proc.stdout.read().decode() if proc.stdout else ""
            assert time.monotonic() < deadline, "the certs step did not turn ready in 90 s"
            time.sleep(0.2)
        time.sleep(0.5)
        assert proc.poll() is None  # ready, and waiting for the run's end
        # The learner writes its summary: the step exits 0 by itself within its 2 s poll.
        (root / "app" / "runs" / "compose").mkdir(exist_ok=True)
        (root / "app" / "runs" / "compose" / "summary.json").write_text("{}")
        out, _ = proc.communicate(timeout=15)
        assert proc.returncode == 0 and b"the learner has finished the run" in out, out.decode()
        (root / "ready").unlink()
    return root


def test_the_certs_step_gives_each_role_only_its_own_files(certs_step: Path):
    for role in ROLES.values():
        assert sorted(p.name for p in (certs_step / "certs" / role).iterdir()) == sorted(
            ["ca.pem", f"{role}.pem", f"{role}.key"]
        ), role
    assert (certs_step / "certs" / "ca" / "ca.key").is_file()


@pytest.mark.parametrize("name", sorted(_role_services()))
def test_compose_service_command_is_valid(name: str, certs_step: Path, tmp_path: Path):
    svc = _services()[name]
    argv = _argv(svc)
    app = tmp_path / "app"  # this container's /app: configs, demos, runs and only its role's certs
    app.mkdir()
    for sub in ("configs", "demos"):
        (app / sub).symlink_to(REPO / sub)
    (app / "certs").symlink_to(certs_step / "certs" / ROLES[argv[0]])
    out = subprocess.run(
        [script(argv[0]), *argv[1:], "--check"], cwd=app, capture_output=True, text=True, timeout=120
    )
    assert out.returncode == 0, out.stdout + out.stderr
    assert out.stdout.startswith("ok:")
    assert "security: mutual TLS, access control" in out.stdout
