"""The container group: compose.yaml run for real by Docker, offline (tests/support/containers.py).

It needs root (to install and start Docker where none runs). Where Docker cannot run the group is skipped,
except where it is required (`make test-container`: DER_REQUIRE_CONTAINER=1), where that is a failure.
"""

from __future__ import annotations

import os
from collections.abc import Iterator
from pathlib import Path

import pytest

from tests.support.containers import Docker, DockerUnavailable, wheelhouse


@pytest.fixture(scope="session")
def container_log(tmp_path_factory: pytest.TempPathFactory) -> Path:
    return tmp_path_factory.mktemp("docker") / "docker.log"


@pytest.fixture(scope="session")
def docker(container_log: Path) -> Iterator[Docker]:
    try:
        engine = Docker(container_log)
    except DockerUnavailable as e:
        if os.environ.get("DER_REQUIRE_CONTAINER") == "1":
            pytest.fail(f"the container group is required here but cannot run: {e}")
        pytest.skip(str(e))
    try:
        yield engine
    finally:
        engine.close()


@pytest.fixture(scope="session")
def der_image(docker: Docker) -> str:
    """der's image built offline from the project's Dockerfile: a debootstrap base and a host wheelhouse."""
    return docker.build("der:test", wheelhouse(), docker.base_image())
