"""The multihost group: der's services on separate network-namespace hosts (tests/support/netns.py).

Namespaces need root. Where they cannot be made the group is skipped, except where it is required
(`make test-multihost`, CI: DER_REQUIRE_MULTIHOST=1 or CI=true), where that is a failure: a group that
silently skipped would pass a CI that tested nothing across a network.
"""

from __future__ import annotations

import os
from collections.abc import Iterator

import pytest

from tests.support.netns import NetnsUnavailable, Network, check_available


def _required() -> bool:
    return os.environ.get("DER_REQUIRE_MULTIHOST") == "1" or os.environ.get("CI", "").lower() == "true"


@pytest.fixture
def net() -> Iterator[Network]:
    try:
        check_available()
    except NetnsUnavailable as e:
        if _required():
            pytest.fail(f"the multihost group is required here but cannot run: {e}")
        pytest.skip(str(e))
    with Network() as network:
        yield network
