"""`der router` on loopback: two client-mode sessions, each linked only to the router, reach each other
through it (a put and a query), and the router stops cleanly on SIGTERM."""

from __future__ import annotations

import json

import pytest
import zenoh

from shared.bus.session import payload_bytes
from tests.support.processes import script, start, terminate
from tests.support.waiting import free_port, wait_for

pytestmark = pytest.mark.integration


def _client(endpoint: str) -> zenoh.Session:
    c = zenoh.Config()
    c.insert_json5("mode", json.dumps("client"))
    c.insert_json5("connect/endpoints", json.dumps([endpoint]))
    c.insert_json5("scouting/multicast/enabled", "false")
    return zenoh.open(c)


def test_two_clients_reach_each_other_through_der_router(tmp_path) -> None:
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    log = tmp_path / "router.log"
    router = start([script("der"), "router", "--listen", endpoint], log)
    try:
        wait_for(lambda: "listening" in log.read_text(), 30, "the router to listen")
        a, b = _client(endpoint), _client(endpoint)
        try:
            got: list[bytes] = []
            sub = b.declare_subscriber("der/t/x", lambda s: got.append(payload_bytes(s)))
            q = b.declare_queryable("der/t/q", lambda query: query.reply(query.key_expr, b"pong"))
            wait_for(lambda: (a.put("der/t/x", b"ping"), got)[1], 10, "a put through the router")
            replies = [payload_bytes(r.ok) for r in a.get("der/t/q", timeout=5) if r.ok is not None]
            assert replies == [b"pong"] and got[0] == b"ping"
            assert len(list(a.info.routers_zid())) == 1 and not list(a.info.peers_zid())
            sub.undeclare()
            q.undeclare()
        finally:
            a.close()
            b.close()
        code, took = terminate(router)
    finally:
        terminate(router)
    assert code == 0 and "der router stopped" in log.read_text(), log.read_text()
    assert took < 5.0
