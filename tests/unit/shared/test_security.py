"""Certificates, session security config and the generated access-control rules (issue 8, parts 2-3).

The rules are checked against a naive reading of Zenoh's semantics (default deny; a message passes on
ingress when a rule of the sender's subject allows its type on a key expression that includes its key).
Over real Zenoh the same rules are exercised in tests/integration/test_security.py.
"""

from __future__ import annotations

import json
import stat
from pathlib import Path

import pytest
from cryptography import x509

from der.cli import main as der_main
from shared.config import BusConfig, ConfigError, SecurityConfig, load_config
from shared.security import certs
from shared.security.session import (
    SecurityError,
    acl_enabled,
    acl_section,
    read_password,
    secure_endpoint,
    session_inserts,
)

pytestmark = pytest.mark.unit


# ---- a naive key-expression inclusion and rule evaluation -----------------------------------------
def _includes(expr: str, key: str) -> bool:
    """Whether key expression `expr` (with * and **) includes the concrete key `key`."""

    def match(e: list[str], k: list[str]) -> bool:
        if not e:
            return not k
        if e[0] == "**":
            return any(match(e[1:], k[i:]) for i in range(len(k) + 1))
        return bool(k) and (e[0] == "*" or e[0] == k[0]) and match(e[1:], k[1:])

    return match(expr.split("/"), key.split("/"))


def _allowed(section: dict, role: str, message: str, key: str, flow: str = "ingress") -> bool:
    subjects = {s["id"] for s in section["subjects"] if role in s.get("cert_common_names", [])}
    rules = {r["id"]: r for r in section["rules"]}
    for policy in section["policies"]:
        if not subjects & set(policy["subjects"]):
            continue
        for rid in policy["rules"]:
            r = rules[rid]
            if (flow in r["flows"] and message in r["messages"] and r["permission"] == "allow"
                    and any(_includes(e, key) for e in r["key_exprs"])):  # fmt: skip
                return True
    return section["default_permission"] == "allow"


def test_naive_key_matcher() -> None:
    assert _includes("a/*/c", "a/b/c") and not _includes("a/*/c", "a/b/d/c")
    assert _includes("a/**", "a/b/c") and _includes("a/**/c", "a/c") and not _includes("a/*", "a")


R = "der/r"
CASES = [
    # role, message, key, allowed: the issue's list first
    ("actor", "put", f"{R}/replay/0/insert", True),
    ("actor", "put", f"{R}/pool/episodes", True),
    ("actor", "put", f"{R}/actor/metrics", True),
    ("actor", "reply", f"{R}/learner/weights", False),  # weights come from the learner only
    ("actor", "declare_queryable", f"{R}/learner/weights", False),
    ("actor", "put", f"{R}/replay/0/priorities", False),
    ("actor", "put", f"{R}/learner/done", False),
    ("actor", "put", f"{R}/learner/progress", False),
    ("actor", "put", f"{R}/ack/a.w0/00000000000000aa", False),  # only shards and the pool ack
    ("actor", "declare_subscriber", f"{R}/replay/0/insert", False),  # no reading others' experience
    ("actor", "liveliness_token", f"{R}/alive/replay/9", False),  # no posing as a shard
    ("actor", "liveliness_token", f"{R}/alive/worker/a.w0", True),
    ("learner", "put", f"{R}/replay/0/insert", False),
    ("learner", "put", f"{R}/pool/episodes", False),
    ("learner", "put", f"{R}/replay/1/priorities", True),
    ("learner", "put", f"{R}/learner/done", True),
    ("learner", "reply", f"{R}/learner/weights", True),
    ("learner", "query", f"{R}/replay/0/sample", True),
    ("replay", "put", f"{R}/ack/a.w0/00000000000000aa", True),
    ("replay", "reply", f"{R}/replay/0/sample", True),
    ("replay", "reply", f"{R}/learner/weights", False),
    ("replay", "query", f"{R}/pool/sample", True),
    ("replay", "put", f"{R}/learner/done", False),
    ("pool", "reply", f"{R}/pool/sample", True),
    ("pool", "put", f"{R}/replay/0/insert", False),
    ("observer", "query", f"{R}/replay/0/stats", True),
    ("observer", "declare_subscriber", f"{R}/learner/done", True),
    ("actor", "declare_subscriber", f"{R}/learner/done", True),  # --until-done
    ("actor", "query", f"{R}/learner/slots", True),  # its workers' global indices
    ("actor", "reply", f"{R}/learner/slots", False),  # only the learner hands them out
    ("learner", "reply", f"{R}/learner/slots", True),
    ("replay", "reply", f"{R}/learner/slots", False),
    ("replay", "declare_subscriber", f"{R}/learner/done", True),
    ("pool", "declare_subscriber", f"{R}/learner/done", True),
    ("pool", "put", f"{R}/learner/done", False),
    ("observer", "put", f"{R}/learner/done", False),
    ("observer", "declare_subscriber", f"{R}/replay/0/insert", False),
    ("observer", "query", f"{R}/replay/0/sample", False),
    ("stranger", "put", f"{R}/replay/0/insert", False),  # a certificate of no known role
    ("actor", "put", "der/other-run/replay/0/insert", False),  # rules are per run
]


@pytest.mark.parametrize("role,message,key,allowed", CASES)
def test_generated_rules_keep_each_role_to_what_it_may_send(
    role: str, message: str, key: str, allowed: bool
) -> None:
    assert _allowed(acl_section("r"), role, message, key) is allowed


def test_rules_deny_by_default_and_leave_egress_open_on_the_run_only() -> None:
    section = acl_section("r")
    assert section["enabled"] is True and section["default_permission"] == "deny"
    assert {s["id"]: s["cert_common_names"] for s in section["subjects"]} == {
        r: [r] for r in ("actor", "replay", "pool", "learner", "observer")
    }
    assert _allowed(section, "observer", "put", f"{R}/replay/0/insert", flow="egress")
    assert not _allowed(section, "observer", "put", "der/other/replay/0/insert", flow="egress")
    ids = [r["id"] for r in section["rules"]]
    assert len(ids) == len(set(ids)), "rule ids must be unique"
    assert json.loads(json.dumps(section)) == section


# ---- session config --------------------------------------------------------------------------------
@pytest.fixture(scope="module")
def deployment(tmp_path_factory: pytest.TempPathFactory) -> Path:
    d = tmp_path_factory.mktemp("certs")
    certs.init(d)
    return d


def _bus(**sec: object) -> BusConfig:
    return BusConfig(security=SecurityConfig(**sec))


def test_security_off_changes_nothing() -> None:
    assert session_inserts(BusConfig(), "replay", "r") == []
    assert not acl_enabled(BusConfig())


def test_tls_turns_on_mtls_refuses_plain_tcp_applies_the_rules_and_fails_unconnected(
    deployment: Path,
) -> None:
    inserts = dict(session_inserts(_bus(tls=True, certs_dir=str(deployment)), "replay", "r"))
    tls = json.loads(inserts["transport/link/tls"])
    assert tls["enable_mtls"] is True and tls["listen_certificate"].endswith("replay.pem")
    assert tls["root_ca_certificate"].endswith("ca.pem") and tls["connect_private_key"].endswith("replay.key")
    assert json.loads(inserts["transport/link/protocols"]) == ["tls"]
    assert json.loads(inserts["access_control"]) == acl_section("r")
    assert inserts["connect/exit_on_failure"] == "true" and int(inserts["connect/timeout_ms"]) == 10_000
    off = dict(session_inserts(_bus(tls=True, certs_dir=str(deployment), acl=False), "replay", "r"))
    assert "access_control" not in off


def test_a_missing_or_foreign_role_certificate_is_refused_with_the_file_named(
    deployment: Path, tmp_path: Path
) -> None:
    with pytest.raises(SecurityError, match=r"certificate .*nowhere/replay\.pem not found|nowhere/ca\.pem"):
        session_inserts(_bus(tls=True, certs_dir=str(tmp_path / "nowhere")), "replay", "r")
    with pytest.raises(SecurityError, match=r"learner\.pem is a certificate for 'learner', not .* 'replay'"):
        session_inserts(_bus(tls=True, certs_dir=str(deployment), cert=str(deployment / "learner.pem")),
                        "replay", "r")  # fmt: skip
    other = tmp_path / "other"
    certs.init_ca(other)
    stranger = certs.issue(other, "replay")
    with pytest.raises(SecurityError, match=r"other/replay\.pem is not signed by the CA in .*ca\.pem"):
        bus = _bus(tls=True, certs_dir=str(deployment), cert=str(stranger.cert), key=str(stranger.key))
        session_inserts(bus, "replay", "r")
    with pytest.raises(ValueError, match="session role"):
        session_inserts(BusConfig(), "intruder", "r")


def test_usrpwd_logs_in_as_the_role(deployment: Path, tmp_path: Path) -> None:
    users = deployment / "users.txt"
    assert stat.S_IMODE(users.stat().st_mode) == 0o600
    inserts = dict(session_inserts(_bus(usrpwd_file=str(users)), "pool", "r"))
    auth = json.loads(inserts["transport/auth/usrpwd"])
    assert auth["user"] == "pool" and auth["password"] == read_password(users, "pool") and auth["password"]
    assert "access_control" not in inserts, "usrpwd names only the connecting side: rules need TLS"
    bad = tmp_path / "users.txt"
    bad.write_text("actor:x\n")
    with pytest.raises(SecurityError, match="no 'user:password' line for user 'pool'"):
        read_password(bad, "pool")


def test_acl_on_without_tls_is_a_config_error() -> None:
    with pytest.raises(ConfigError, match="bus.security.acl=true needs bus.security.tls=true"):
        load_config(None, ["bus.security.acl=true"])


def test_with_tls_tcp_endpoints_become_tls() -> None:
    assert secure_endpoint("tcp/127.0.0.1:7447", True) == "tls/127.0.0.1:7447"
    assert secure_endpoint("tcp/127.0.0.1:7447", False) == "tcp/127.0.0.1:7447"
    assert secure_endpoint("tls/10.0.0.1:1", True) == "tls/10.0.0.1:1"


# ---- certificates ----------------------------------------------------------------------------------
def test_init_makes_a_ca_and_one_certificate_per_role_signed_by_it(deployment: Path) -> None:
    ca = x509.load_pem_x509_certificate((deployment / "ca.pem").read_bytes())
    for role in certs.CERT_ROLES:
        cert = x509.load_pem_x509_certificate((deployment / f"{role}.pem").read_bytes())
        cert.verify_directly_issued_by(ca)
        assert certs.common_name(deployment / f"{role}.pem") == role
        assert stat.S_IMODE((deployment / f"{role}.key").stat().st_mode) == 0o600
    assert stat.S_IMODE((deployment / "ca.key").stat().st_mode) == 0o600


def test_issue_refuses_an_unknown_role_a_missing_ca_and_overwriting(deployment: Path, tmp_path: Path) -> None:
    with pytest.raises(certs.CertError, match="role 'admin' is not one of"):
        certs.issue(deployment, "admin")
    with pytest.raises(certs.CertError, match="make the CA first with `der certs init"):
        certs.issue(tmp_path, "actor")
    with pytest.raises(certs.CertError, match="exists; pass --force"):
        certs.issue(deployment, "actor")
    p = certs.issue(deployment, "actor", hosts=["actor-2.lab", "10.1.2.3"], out_name="actor-2")
    san = x509.load_pem_x509_certificate(p.cert.read_bytes()).extensions.get_extension_for_class(
        x509.SubjectAlternativeName
    )
    assert "actor-2.lab" in san.value.get_values_for_type(x509.DNSName)
    assert certs.common_name(p.cert) == "actor"


def test_each_deployment_has_its_own_ca_name(deployment: Path, tmp_path: Path) -> None:
    other = certs.init_ca(tmp_path)
    a = x509.load_pem_x509_certificate((deployment / "ca.pem").read_bytes()).subject
    b = x509.load_pem_x509_certificate(other.ca.read_bytes()).subject
    assert a != b


def test_der_certs_cli(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    d = tmp_path / "c"
    assert der_main(["certs", "init", str(d)]) == 0
    assert der_main(["certs", "init", str(d)]) == 2  # never overwrites without --force
    assert der_main(["certs", "issue", str(d), "actor", "--name", "actor-b"]) == 0
    capsys.readouterr()
    assert der_main(["certs", "show", str(d)]) == 0
    shown = capsys.readouterr().out
    assert "actor-b.pem" in shown and "role actor" in shown and "NOT signed" not in shown
    assert der_main(["certs", "acl", "--run-id", "r"]) == 0
    assert json.loads(capsys.readouterr().out) == acl_section("r")


def test_a_bundle_holds_one_role_and_never_the_ca_key(deployment: Path, tmp_path: Path) -> None:
    out = tmp_path / "learner"
    paths = certs.bundle(deployment, "learner", out)
    assert sorted(p.name for p in out.iterdir()) == ["ca.pem", "learner.key", "learner.pem"]
    assert paths == certs.role_paths(out, "learner")
    assert paths.key.read_bytes() == (deployment / "learner.key").read_bytes()
    assert stat.S_IMODE(paths.key.stat().st_mode) == 0o600
    certs.check_role_cert(paths, "learner")  # what the service's own check accepts
    certs.bundle(deployment, "learner", out)  # again: replaces, never refuses
    with pytest.raises(certs.CertError, match="not 'actor'"):
        certs.bundle(deployment, "actor", tmp_path / "x", name="learner")  # a learner's files as an actor's
    with pytest.raises(certs.CertError, match="not found"):
        certs.bundle(tmp_path / "empty", "pool", tmp_path / "y")


def test_der_certs_bundle_cli(deployment: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    assert der_main(["certs", "bundle", str(deployment), str(tmp_path / "b"), "pool", "actor"]) == 0
    assert "no CA key" in capsys.readouterr().out
    assert sorted(p.name for p in (tmp_path / "b").iterdir()) == ["actor", "pool"]
    assert sorted(p.name for p in (tmp_path / "b" / "pool").iterdir()) == ["ca.pem", "pool.key", "pool.pem"]
    assert der_main(["certs", "bundle", str(tmp_path / "none"), str(tmp_path / "q"), "pool"]) == 2
    assert "not found" in capsys.readouterr().err


def test_the_checks_name_a_missing_certificate_and_say_what_is_on(deployment: Path, tmp_path: Path) -> None:
    from shared.service.preflight import PreflightError, check_security

    cfg = load_config(None, ["run_id=r", "bus.security.tls=true", f"bus.security.certs_dir={deployment}"])
    assert check_security(cfg, ("replay", "observer")) == [
        f"security: mutual TLS, access control (certificates in {deployment})"
    ]
    assert check_security(load_config(None, ["run_id=r"]), ("replay",)) == []
    missing = load_config(None, ["run_id=r", "bus.security.tls=true", f"bus.security.certs_dir={tmp_path}"])
    with pytest.raises(PreflightError, match=r"bus.security.tls: .*ca\.pem not found"):
        check_security(missing, ("learner",))
