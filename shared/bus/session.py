"""Zenoh sessions: the config der's sessions open with, the spawn-only guard, publishers that BLOCK,
and the payload helpers.

ZENOH.md pitfalls this module encodes: never fork after a session exists; publishers BLOCK.
"""

from __future__ import annotations

import json
import logging
import os
import secrets
from typing import Any

import zenoh

from shared.config import BusConfig
from shared.security.session import SecurityError, diagnose, secure_endpoint, session_inserts

log = logging.getLogger("der.bus")


_session_pid: int | None = None


def zenoh_config(
    bus: BusConfig, listen: list[str], connect: list[str], role: str = "observer", run_id: str = ""
) -> zenoh.Config:
    """The session config of a service of `role` in run `run_id` (the role picks its certificate and its
    access-control identity when bus.security is on; shared.security.session)."""
    tls = bus.security.tls
    listen = [secure_endpoint(e, tls) for e in listen]
    connect = [secure_endpoint(e, tls) for e in connect]
    c = zenoh.Config()
    c.insert_json5("mode", json.dumps(bus.mode))
    if bus.mode == "peer":
        c.insert_json5("listen/endpoints", json.dumps(listen))
    c.insert_json5("connect/endpoints", json.dumps(connect))
    c.insert_json5("scouting/multicast/enabled", json.dumps(bus.multicast))
    c.insert_json5("transport/link/tx/lease", str(bus.lease_ms))
    c.insert_json5("transport/shared_memory/enabled", json.dumps(bus.shared_memory))
    c.insert_json5("transport/shared_memory/transport_optimization/pool_size", str(bus.shm_pool_mib * 2**20))
    # Zenoh accepts messages up to 1 GiB by default. Refuse at the session what no service would accept:
    # max_message_size for the network links, and the low-pass filter, which alone also covers shared
    # memory between processes on one host (ZENOH.md). Zenoh drops those silently, so the session's limit
    # is twice the service's: a message up to that still reaches the service, which rejects and counts it
    # (and tells an acknowledged sender); only one beyond it is dropped unseen, before it costs memory.
    limit = 2 * bus.max_payload_bytes + ZENOH_HEADROOM_BYTES
    c.insert_json5("transport/link/rx/max_message_size", str(limit))
    size_filter = {"id": "der-max-payload", "flows": ["ingress"], "messages": ["put", "query", "reply"],
                   "key_exprs": ["**"], "size_limit": limit}  # fmt: skip
    c.insert_json5("low_pass_filter", json.dumps([size_filter]))
    for path, value in session_inserts(bus, role, run_id):
        c.insert_json5(path, value)
    return c


ZENOH_HEADROOM_BYTES = 64 * 1024


def new_incarnation() -> str:
    """A fresh 64-bit id for one life of a sender (16 hex digits,
    shared.protocol.messages.INCARNATION_PATTERN)."""
    return secrets.token_hex(8)


def _fallback_listen(hub: str) -> str:
    """Same protocol and host as the hub, any free port."""
    proto, _, rest = hub.partition("/")
    host = rest.rsplit(":", 1)[0]
    return f"{proto}/{host}:0"


def open_session(bus: BusConfig, role: str = "observer", run_id: str = "") -> zenoh.Session:
    """Open a session; the first process on a host takes the hub endpoint, the others connect to it.

    With bus.security on, a session that cannot connect with its credentials raises SecurityError with
    the reason (refused certificate, wrong password, nobody listening), never runs unconnected.
    """
    global _session_pid
    if _session_pid is not None and _session_pid != os.getpid():
        # Module state survived into a forked child whose parent had a session (ZENOH.md: fork is broken).
        raise RuntimeError("a Zenoh session was opened before fork; use the spawn start method")
    zenoh.init_log_from_env_or("error")
    listen, connect = list(bus.listen), list(bus.connect)
    if bus.hub and bus.mode == "peer":
        try:
            # The hub holder only listens: connecting to its own endpoint is refused (CONNECTION_TO_SELF).
            session = _open(bus, [bus.hub, *listen], connect, role, run_id)
            _session_pid = os.getpid()
            return session
        except zenoh.ZError as e:
            if "in use" not in str(e):
                raise
        listen = [_fallback_listen(bus.hub), *listen]
    if bus.hub:
        connect = [bus.hub, *connect]
    elif bus.mode == "peer" and not listen:
        listen = ["tcp/127.0.0.1:0"]
    session = _open(bus, listen, connect, role, run_id)
    _session_pid = os.getpid()
    return session


def _open(bus: BusConfig, listen: list[str], connect: list[str], role: str, run_id: str) -> zenoh.Session:
    secured = bus.security.tls or bool(bus.security.usrpwd_file)
    try:
        return zenoh.open(zenoh_config(bus, listen, connect, role, run_id))
    except zenoh.ZError as e:
        if not secured or "in use" in str(e) or not connect:
            raise
        endpoint = secure_endpoint(connect[0], bus.security.tls)
        raise SecurityError(
            f"the {role} session could not connect with its credentials: {diagnose(endpoint, bus, role)}"
        ) from None


def payload_bytes(obj: Any) -> bytes:
    """Bytes of a sample's or query's payload (b'' when none)."""
    p = getattr(obj, "payload", None)
    return b"" if p is None else p.to_bytes()


def payload_size(obj: Any) -> int:
    """Length of a sample's, query's or reply's payload without copying it (0 when none)."""
    if isinstance(obj, (bytes, bytearray, memoryview)):
        return len(obj)
    ok = getattr(obj, "ok", None)  # a query reply: its sample's payload
    p = getattr(ok if ok is not None else obj, "payload", None)
    return 0 if p is None else len(p)


def blocking_publisher(session: zenoh.Session, key: str) -> zenoh.Publisher:
    return session.declare_publisher(
        key,
        congestion_control=zenoh.CongestionControl.BLOCK,
        priority=zenoh.Priority.DATA_HIGH,
        reliability=zenoh.Reliability.RELIABLE,
    )
