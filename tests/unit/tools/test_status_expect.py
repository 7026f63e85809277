"""`der status --expect` (compose.yaml's healthchecks) and `der-actor --actor-id auto`: their checks of
what they are given, without a bus (the live case is in tests/integration/test_until_done.py)."""

from __future__ import annotations

import argparse
import socket

import pytest

from der.cli import main as der_main
from der.status import _expected_live
from services.actor.__main__ import actor_id

pytestmark = pytest.mark.unit


def test_expected_live_needs_every_role_and_instance_asked_for(capsys: pytest.CaptureFixture[str]) -> None:
    members = [("r", "pool", "0"), ("r", "replay", "1")]
    assert _expected_live([("pool",), ("replay", "1")], members) == 0
    assert "live: pool, replay/1" in capsys.readouterr().out
    assert _expected_live([("replay", "0")], members) == 1
    assert _expected_live([("learner",)], members) == 1
    assert "not live: learner" in capsys.readouterr().out


@pytest.mark.parametrize("argv,says", [
    (["--expect", "bogus"], "--expect 'bogus'"),
    (["--expect", "replay/"], "--expect 'replay/'"),
    (["--as", "x", "--run-id", "r"], "--as 'x'"),
    (["--as", "learner"], "give --run-id"),
])  # fmt: skip
def test_status_refuses_what_it_cannot_check(
    argv: list[str], says: str, capsys: pytest.CaptureFixture[str]
) -> None:
    assert der_main(["status", *argv]) == 2
    assert says in capsys.readouterr().err


def test_actor_id_auto_is_the_host_name_and_a_bad_id_is_refused() -> None:
    assert actor_id("auto") == socket.gethostname()
    assert actor_id("host-2.a") == "host-2.a"
    with pytest.raises(argparse.ArgumentTypeError, match="may only contain"):
        actor_id("a/b")
    with pytest.raises(argparse.ArgumentTypeError, match="at most 59"):
        actor_id("x" * 60)
