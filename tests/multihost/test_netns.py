"""The test hosts themselves: a namespace and a bridge left by a test process that was killed before its
cleanup (their names carry its pid) are removed by the next Network, and a live one's are kept."""

from __future__ import annotations

import subprocess

import pytest

from tests.support.netns import Network, sweep_stale

pytestmark = pytest.mark.multihost

DEAD_PID = 4_194_304  # Linux pids are below pid_max, which is at most 4194304: never a live pid


def _names(*args: str) -> str:
    return subprocess.run(["ip", *args], capture_output=True, text=True, check=True).stdout


def test_namespaces_and_bridges_of_a_dead_test_process_are_swept(net: Network) -> None:
    ns, bridge = f"der{DEAD_PID}n0-hub", f"dbr{DEAD_PID}x0"
    subprocess.run(["ip", "netns", "add", ns], check=True)
    subprocess.run(["ip", "link", "add", bridge, "type", "bridge"], check=True)
    net.host("kept")
    sweep_stale()
    assert ns not in _names("netns", "list") and bridge not in _names("link", "show")
    assert net.bridge in _names("link", "show") and net.hosts["kept"].ns in _names("netns", "list")
