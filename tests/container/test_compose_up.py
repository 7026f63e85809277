"""`docker compose up` as a user runs it: compose.yaml unchanged, its image built offline from the
project's Dockerfile, two actor containers (`--scale actor=2`), mutual TLS and access rules on. It trains
point-insertion to its stop rule, every container exits 0 by itself, `up --exit-code-from learner` returns
0, no container can read another role's key, and `down` leaves nothing behind."""

from __future__ import annotations

import json
import os
import subprocess
import time
from pathlib import Path

import pytest

from tests.support.containers import Compose, Docker

pytestmark = [pytest.mark.container, pytest.mark.slow]

SUCCESS = 0.5
ROLE_OF = {"pool": "pool", "replay-0": "replay", "replay-1": "replay", "learner": "learner", "actor": "actor"}
ENDED = {  # what each service says when it ends because the run is over (not because compose stopped it)
    # The certs step notices the learner's summary within 2 s; compose may stop it first (the test of
    # compose.yaml in tests/system/ shows it ends by itself).
    "certs": ("the learner has finished the run", "certs step stopped"),
    "learner": ("stopping: success_rate",),
    **{s: ("the learner ended the run",) for s in ("pool", "replay-0", "replay-1", "actor")},
}
READABLE = (  # every key or certificate a container might reach: the image's mount points, and runs/
    "for f in /app/certs/* /certs/*/* /app/runs/*/* /app/runs/*/*/*; do "
    'case "$f" in *.key|*.pem) [ -r "$f" ] && echo "$f";; esac; done; true'
)


def _running(compose: Compose) -> dict[str, int]:
    counts: dict[str, int] = {}
    for c in compose.containers(all_states=False):
        counts[Compose.service_of(c)] = counts.get(Compose.service_of(c), 0) + 1
    return counts


def test_compose_up_trains_with_tls_and_every_container_exits_0(
    docker: Docker, der_image: str, tmp_path: Path
):
    project = f"dertest{os.getpid()}"
    env = {"DER_IMAGE": der_image, "DER_ARGS": f"--set stop.success_rate={SUCCESS} --set stop.time_s=480"}
    compose = Compose(docker, project, env, tmp_path / "compose.log")
    up_log = tmp_path / "up.log"
    try:
        up = compose.popen(
            "up", "--no-build", "--scale", "actor=2", "--exit-code-from", "learner", out=up_log
        )
        want = {"pool": 1, "replay-0": 1, "replay-1": 1, "learner": 1, "actor": 2}
        deadline = time.monotonic() + 240
        while any((running := _running(compose)).get(k, 0) < n for k, n in want.items()):
            assert up.poll() is None, (
                f"compose up ended early ({up.returncode}):\n{up_log.read_text()[-4000:]}"
            )
            assert time.monotonic() < deadline, f"services not all running after 240 s: {running}"
            time.sleep(2)

        # Each service container holds its own role's certificate and key, read-only, and nothing else.
        for c in compose.containers(all_states=False):
            service = Compose.service_of(c)
            if service not in ROLE_OF:
                continue
            role, index = ROLE_OF[service], int(c["Config"]["Labels"]["com.docker.compose.container-number"])
            seen = compose.exec(service, index, "sh", "-c", READABLE)
            assert seen.returncode == 0, seen.stderr
            assert set(seen.stdout.split()) == {
                "/app/certs/ca.pem",
                f"/app/certs/{role}.pem",
                f"/app/certs/{role}.key",
            }, (service, seen.stdout)
            certs_mount = [m for m in c["Mounts"] if m["Destination"] == "/app/certs"]
            assert len(certs_mount) == 1 and certs_mount[0]["RW"] is False, c["Mounts"]
            assert not any(m["Destination"].startswith("/certs") for m in c["Mounts"]), c["Mounts"]
            assert compose.exec(service, index, "cat", "/certs/ca/ca.key").returncode != 0
        # compose's --scale gives each actor container its own actor id (its hostname), so its own seeds.
        actor_ids = {compose.exec("actor", i, "hostname").stdout.strip() for i in (1, 2)}
        assert len(actor_ids) == 2 and "" not in actor_ids

        try:
            rc = up.wait(600)
        except subprocess.TimeoutExpired:
            up.kill()
            pytest.fail(f"compose up did not return in 600 s:\n{up_log.read_text()[-4000:]}")
        assert rc == 0, up_log.read_text()[-4000:]

        containers = compose.containers()
        by_service: dict[str, int] = {}
        for c in containers:
            service = Compose.service_of(c)
            by_service[service] = by_service.get(service, 0) + 1
            assert c["State"]["Status"] == "exited" and c["State"]["ExitCode"] == 0, (c["Name"], c["State"])
            logs = subprocess.run(["docker", "logs", c["Id"]], capture_output=True, text=True, timeout=60)
            # Ended by the run's end, each by itself: not only stopped by compose after the learner left.
            said = logs.stdout + logs.stderr
            assert any(line in said for line in ENDED[service]), (c["Name"], said[-3000:])
        assert by_service == {"certs": 1, **want}
        for actor_id in actor_ids:
            assert f"der.actor.{actor_id}:" in up_log.read_text()

        learner = next(c for c in containers if Compose.service_of(c) == "learner")
        out = tmp_path / "summary.json"
        subprocess.run(
            ["docker", "cp", f"{learner['Id']}:/app/runs/compose/summary.json", str(out)],
            check=True,
            timeout=60,
        )
        summary = json.loads(out.read_text())
        assert summary["final_success_rate"] >= SUCCESS, summary
        assert summary["reason"].startswith("success_rate"), summary["reason"]
    finally:
        compose.down()
    assert compose.containers() == []
    assert compose.volumes() == []
