"""Fixtures of the integration tests (their helpers are tests/support/cluster.py)."""

from __future__ import annotations

import contextlib
from collections.abc import Callable

import pytest
import zenoh

from shared.config import RunConfig
from tests.support.cluster import client_session, new_cfg


@pytest.fixture
def make_cfg(tmp_path_factory: pytest.TempPathFactory) -> Callable[..., RunConfig]:
    """cfg factory (see new_cfg), each config with its own temp out_dir."""
    return lambda *overrides: new_cfg(tmp_path_factory.mktemp("runs"), *overrides)


@pytest.fixture
def client() -> Callable[[RunConfig], contextlib.AbstractContextManager[zenoh.Session]]:
    """Opens a test-side session for a config (a context manager that closes it)."""
    return client_session
