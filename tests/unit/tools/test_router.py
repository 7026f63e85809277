"""`der router` refuses what it does not offer (security through a router) and bad configs, saying why."""

from __future__ import annotations

import pytest

from der.cli import main

pytestmark = pytest.mark.unit


@pytest.mark.parametrize("flag", [["--certs", "runs/certs"], ["--usrpwd", "runs/certs/usrpwd.txt"],
                                  ["--set", "bus.security.tls=true"]])  # fmt: skip
def test_security_through_a_router_is_refused_with_the_reason(flag, capsys) -> None:
    assert main(["router", *flag]) == 2
    err = capsys.readouterr().err
    assert "der router" in err and "not offered yet" in err


def test_a_bad_config_key_is_refused_with_its_name(capsys) -> None:
    assert main(["router", "--set", "bus.lease_ms=10"]) == 2
    assert "lease_ms" in capsys.readouterr().err
