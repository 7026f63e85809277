"""Authentication, encryption and access control of der's Zenoh sessions (issue 8), as config only.

- Mutual TLS: every link is TLS, each side shows a certificate signed by the deployment's CA whose
  common name is its role (shared.security.certs); plain TCP and peers without such a certificate are refused.
- usrpwd (Zenoh user/password): the lighter option; each service logs in as its role. It proves who
  connects, not who is listening, and encrypts nothing: access rules need TLS.
- Access control: rules generated from the roles (`acl_section`). Every service enforces them on what
  reaches it (ingress): a message from a peer is let through only when that peer's role may send it.
  In a full mesh every message enters each honest service through its own filter.

No Zenoh import here: this module builds the JSON that shared.bus inserts into a zenoh.Config.
"""

from __future__ import annotations

import json
import socket
import ssl
from pathlib import Path
from typing import TYPE_CHECKING, Any

from shared.config import BusConfig

if TYPE_CHECKING:  # shared.security.certs loads cryptography (~70 ms): only sessions with TLS on import it
    from shared.security.certs import CertPaths

ROOT_ANY_RUN = "der/*"
ALL_MESSAGES = ["put", "delete", "declare_subscriber", "query", "reply", "declare_queryable",
                "liveliness_token", "liveliness_query", "declare_liveliness_subscriber"]  # fmt: skip
SESSION_ROLES = ("actor", "replay", "pool", "learner", "observer")


class SecurityError(RuntimeError):
    """A session that must not run: credentials missing, refused, or no peer reachable with them."""


# ---- what each role may send (ingress rules at every other service) ---------------------------------
def _role_rules(base: str) -> dict[str, dict[str, list[str]]]:
    """Per role, per Zenoh message type, the key expressions that role may send. `base` is der/<run>."""
    alive = f"{base}/alive/**"
    any_stats = [f"{base}/*/*/stats"]
    answers = [f"{base}/learner/weights", f"{base}/learner/slots", f"{base}/learner/*/stats"]  # the learner's
    done = f"{base}/learner/done"  # --until-done: every service may hear the run's end; the learner says it
    watch = {"declare_liveliness_subscriber": [alive], "liveliness_query": [alive]}
    return {
        "actor": {  # the actor service and its workers
            "put": [
                f"{base}/replay/*/insert",
                f"{base}/pool/episodes",
                f"{base}/actor/metrics",
                f"{base}/actor/debug/episodes",
            ],
            "declare_subscriber": [f"{base}/ack/**", done],
            "query": [f"{base}/learner/weights", f"{base}/learner/slots"],
            "declare_queryable": [f"{base}/worker/*/stats", f"{base}/actor/*/stats"],
            "reply": [f"{base}/worker/*/stats", f"{base}/actor/*/stats"],
            "liveliness_token": [f"{base}/alive/actor/*", f"{base}/alive/worker/*"],
            "reply#alive": [f"{base}/alive/actor/*", f"{base}/alive/worker/*"],
            **watch,
        },
        "replay": {
            "put": [f"{base}/ack/**"],
            "declare_subscriber": [f"{base}/replay/*/insert", f"{base}/replay/*/priorities", done],
            "query": [f"{base}/pool/sample"],
            "declare_queryable": [
                f"{base}/replay/*/sample",
                f"{base}/replay/*/stats",
                f"{base}/replay/*/checkpoint",
            ],
            "reply": [f"{base}/replay/*/sample", f"{base}/replay/*/stats", f"{base}/replay/*/checkpoint"],
            "liveliness_token": [f"{base}/alive/replay/*"],
            "reply#alive": [f"{base}/alive/replay/*"],
            **watch,
        },
        "pool": {
            "put": [f"{base}/ack/**"],
            "declare_subscriber": [f"{base}/pool/episodes", done],
            "declare_queryable": [f"{base}/pool/sample", f"{base}/pool/*/stats", f"{base}/pool/*/checkpoint"],
            "reply": [f"{base}/pool/sample", f"{base}/pool/*/stats", f"{base}/pool/*/checkpoint"],
            "liveliness_token": [f"{base}/alive/pool/*"],
            "reply#alive": [f"{base}/alive/pool/*"],
            **watch,
        },
        "learner": {  # the learner and its feeder process
            "put": [f"{base}/replay/*/priorities", f"{base}/learner/progress", f"{base}/learner/done"],
            "declare_subscriber": [f"{base}/actor/metrics", f"{base}/actor/debug/episodes"],
            "query": [f"{base}/replay/*/sample", *any_stats],
            "declare_queryable": answers,
            "reply": answers,
            "liveliness_token": [f"{base}/alive/learner/*"],
            "reply#alive": [f"{base}/alive/learner/*"],
            **watch,
        },
        "observer": {  # der run's launcher, der status: watch and ask, never send data
            "declare_subscriber": [f"{base}/learner/progress", f"{base}/learner/done"],
            "query": [*any_stats, f"{base}/*/*/checkpoint"],
            **watch,
            "liveliness_query": [alive, f"{ROOT_ANY_RUN}/alive/**"],  # der status without --run-id
        },
    }


def acl_section(run_id: str) -> dict[str, Any]:
    """Zenoh's `access_control` section for a run: deny by default, allow what each role may send.

    A peer is matched by the common name of its TLS certificate. (Zenoh's usrpwd names only the side
    that connects, so a peer could not tell who it connected to: rules are matched on certificates.)
    Rules apply on ingress: each service filters what reaches it.
    """
    base = f"der/{run_id}"
    rules: list[dict[str, Any]] = []
    subjects: list[dict[str, Any]] = []
    policies: list[dict[str, Any]] = []
    for role, allowed in _role_rules(base).items():
        subjects.append({"id": role, "cert_common_names": [role]})
        ids = ["egress"]
        for message, key_exprs in allowed.items():
            rule_id = f"{role}-{message}"
            rules.append({"id": rule_id, "permission": "allow", "flows": ["ingress"],
                          "messages": [message.split("#")[0]], "key_exprs": key_exprs})  # fmt: skip
            ids.append(rule_id)
        policies.append({"id": role, "rules": ids, "subjects": [role]})
    # What a service sends out is its own: egress is open on the run's keys. Nothing reaches a peer that
    # did not declare interest, and a declaration from a role that may not receive it (a subscriber to
    # experience from an actor certificate, a queryable for samples from an observer) is refused on
    # ingress above, so no data is routed to it.
    rules.insert(0, {"id": "egress", "permission": "allow", "flows": ["egress"], "messages": ALL_MESSAGES,
                     "key_exprs": [f"{base}/**"]})  # fmt: skip
    return {"enabled": True, "default_permission": "deny", "rules": rules, "subjects": subjects,
            "policies": policies}  # fmt: skip


# ---- provenance of pool episodes --------------------------------------------------------------------
PROVENANCE_ACTOR = "mtls-acl:actor"  # an actor certificate: only actors may put episodes (the rules)


def provenance(bus: BusConfig) -> str:
    """What a service with this bus config knows of who sent what it received: the pool stamps each
    episode it admits with it (EpisodeRecord.provenance)."""
    sec = bus.security
    if sec.tls and acl_enabled(bus):
        return PROVENANCE_ACTOR
    if sec.tls:
        return "mtls:any-role"  # a certificate of the run's CA, of any role
    if sec.usrpwd_file:
        return "usrpwd:any-user"
    return "none"


def required_provenance(bus: BusConfig) -> str | None:
    """What a shard with this bus config requires of a pool episode before it enters its demo zone: with
    access control on, that an actor certificate sent it (an episode admitted earlier without security,
    say by a pool restored from such a run, is refused); None when it requires nothing."""
    return PROVENANCE_ACTOR if bus.security.tls and acl_enabled(bus) else None


# ---- session config --------------------------------------------------------------------------------
def secure_endpoint(endpoint: str, tls: bool) -> str:
    """With TLS on, a tcp/ endpoint is used as tls/ (same host and port); others are kept as written."""
    return "tls/" + endpoint[4:] if tls and endpoint.startswith("tcp/") else endpoint


def cert_paths(bus: BusConfig, role: str) -> CertPaths:
    from shared.security.certs import CertPaths, role_paths

    sec = bus.security
    default = role_paths(sec.certs_dir, role)
    return CertPaths(
        ca=Path(sec.ca) if sec.ca else default.ca,
        cert=Path(sec.cert) if sec.cert else default.cert,
        key=Path(sec.key) if sec.key else default.key,
    )


def read_password(path: str | Path, user: str) -> str:
    """The password of `user` in a usrpwd dictionary file ('user:password' lines)."""
    try:
        lines = Path(path).read_text().splitlines()
    except OSError as e:
        raise SecurityError(f"bus.security.usrpwd_file {path}: {e.strerror}") from None
    for line in lines:
        name, sep, password = line.partition(":")
        if sep and name == user and password:
            return password
    raise SecurityError(f"bus.security.usrpwd_file {path} has no 'user:password' line for user {user!r}")


def acl_enabled(bus: BusConfig) -> bool:
    sec = bus.security
    return sec.acl if sec.acl is not None else sec.tls


def session_inserts(bus: BusConfig, role: str, run_id: str) -> list[tuple[str, str]]:
    """(config path, JSON) pairs that turn security on for a session of `role`; [] when all is off."""
    if role not in SESSION_ROLES:
        raise ValueError(f"session role {role!r} is not one of {', '.join(SESSION_ROLES)}")
    sec = bus.security
    out: list[tuple[str, str]] = []
    if sec.tls:
        from shared.security.certs import CertError, check_role_cert

        paths = cert_paths(bus, role)
        try:
            check_role_cert(paths, role)
        except CertError as e:
            raise SecurityError(f"bus.security.tls is on but {e}") from None
        tls = {
            "root_ca_certificate": str(paths.ca),
            "listen_certificate": str(paths.cert),
            "listen_private_key": str(paths.key),
            "connect_certificate": str(paths.cert),
            "connect_private_key": str(paths.key),
            "enable_mtls": True,
            "verify_name_on_connect": bool(sec.verify_names),
        }
        out.append(("transport/link/tls", json.dumps(tls)))
        out.append(("transport/link/protocols", json.dumps(["tls"])))  # plain TCP is refused
    if sec.usrpwd_file:
        password = read_password(sec.usrpwd_file, role)
        auth = {"user": role, "password": password, "dictionary_file": str(sec.usrpwd_file)}
        out.append(("transport/auth/usrpwd", json.dumps(auth)))
    if acl_enabled(bus):
        if sec.acl_file:
            try:
                section = json.loads(Path(sec.acl_file).read_text())
            except (OSError, ValueError) as e:
                raise SecurityError(f"bus.security.acl_file {sec.acl_file}: {e}") from None
        else:
            if not run_id:
                raise SecurityError("access control needs the run id (its rules name der/<run_id>/ keys)")
            section = acl_section(run_id)
        out.append(("access_control", json.dumps(section)))
    if sec.tls or sec.usrpwd_file:
        # A service whose credentials are refused must fail, never run unconnected (ZENOH.md: a peer
        # with a wrong password otherwise opens "successfully" with no connection at all).
        out.append(("connect/timeout_ms", str(int(sec.connect_timeout_s * 1000))))
        out.append(("connect/exit_on_failure", "true"))
    return out


# ---- why a connection failed ------------------------------------------------------------------------
def _host_port(endpoint: str) -> tuple[str, int] | None:
    proto, _, rest = endpoint.partition("/")
    rest = rest.split("#", 1)[0]
    host, _, port = rest.rpartition(":")
    if proto not in ("tls", "tcp") or not port.isdigit():
        return None
    return host.strip("[]"), int(port)


def diagnose(endpoint: str, bus: BusConfig, role: str, timeout_s: float = 3.0) -> str:
    """A human reason why a secured session could not connect to `endpoint` (best effort, no Zenoh)."""
    hp = _host_port(endpoint)
    if hp is None:
        return f"could not connect to {endpoint}"
    host, port = hp
    try:
        raw = socket.create_connection((host, port), timeout=timeout_s)
    except OSError as e:
        return f"nothing accepts connections at {endpoint} ({e.strerror or e}); is the hub's service running?"
    if not bus.security.tls:
        raw.close()
        return (f"{endpoint} accepts connections but refused this session: check user {role!r} and its "
                f"password in bus.security.usrpwd_file, and that both sides use the same file")  # fmt: skip
    paths = cert_paths(bus, role)
    ctx = ssl.create_default_context(ssl.Purpose.SERVER_AUTH, cafile=str(paths.ca))
    ctx.check_hostname = False
    ctx.load_cert_chain(str(paths.cert), str(paths.key))
    try:
        with ctx.wrap_socket(raw, server_hostname=host) as tls:
            tls.settimeout(1.0)
            try:
                tls.recv(1)  # TLS 1.3: a refused client certificate shows up as an alert after the handshake
            except TimeoutError:
                return (f"{endpoint} accepted this service's certificate ({paths.cert}) but the Zenoh "
                        "session did not open within bus.security.connect_timeout_s")  # fmt: skip
    except ssl.SSLCertVerificationError as e:
        return (f"the certificate of {endpoint} is not signed by this service's CA ({paths.ca}): "
                f"{e.verify_message}")  # fmt: skip
    except ssl.SSLError as e:
        reason = (e.reason or str(e)).lower()
        # unknown CA; a bad or unknown certificate; decrypt error: signed by another CA of the same name
        if any(
            m in reason for m in ("unknown_ca", "unknown ca", "certificate", "decrypt_error", "decrypt error")
        ):
            return (f"{endpoint} refused this service's certificate ({paths.cert}: not signed by the CA it "
                    f"trusts; {e.reason})")  # fmt: skip
        if "wrong version" in reason or "record" in reason:
            return f"{endpoint} does not speak TLS (a plain tcp/ listener?): {e.reason}"
        return f"TLS with {endpoint} failed: {e.reason or e}"
    except OSError as e:
        return f"TLS with {endpoint} failed: {e}"
    return f"{endpoint} closed the connection after the TLS handshake"
