"""`der run --certs DIR` (mutual TLS and access control, issue 8 parts 2-3) trains to its target while an
outsider without a certificate and an insider holding the run's actor certificate try every attack of
test_rogue_peer_run.py: the outsider reaches nothing, and the access rules stop every message the
insider's role may not send before any service has to refuse it. What an actor certificate may send,
successful metrics and pool episodes in the name of a worker that never held a token, the learner and
the pool refuse and count."""

from __future__ import annotations

import json
import os
import time
from collections import Counter
from typing import Any

import pytest
import zenoh

from shared.bus.session import blocking_publisher, open_session, zenoh_config
from shared.config import BusConfig, load_config
from shared.protocol.keys import Keys
from shared.protocol.messages import Done
from shared.security import certs
from tests.support.paths import REPO
from tests.support.processes import script, start, terminate
from tests.support.rogue_peer import ITERATION, TARGET, _answer, _attack_until_it_ends, _bad_replies
from tests.support.waiting import free_port

pytestmark = pytest.mark.system


def test_der_run_with_tls_trains_while_an_outsider_and_an_insider_attack(tmp_path) -> None:
    port, run_id = free_port(), f"secure{os.getpid()}"
    hub = f"tcp/127.0.0.1:{port}"
    certs_dir = tmp_path / "certs"
    certs.init(certs_dir)
    run = start([
        script("der"), "run", str(REPO / "configs" / "point-insertion.yaml"), "--out", str(tmp_path / "runs"),
        "--certs", str(certs_dir), "--set", f"bus.hub={hub}", "--set", f"run_id={run_id}",
        "--set", f"stop.success_rate={TARGET}", "--set", "stop.time_s=420", "--set", ITERATION,
    ], tmp_path / "run.log")  # fmt: skip
    time.sleep(3.0)  # `der run` takes the hub
    cfg = load_config(None, [f"run_id={run_id}", f"bus.hub={hub}", f"out_dir={tmp_path / 'runs'}",
                             "bus.security.tls=true", f"bus.security.certs_dir={certs_dir}"])  # fmt: skip
    keys = Keys(run_id)
    insider = open_session(cfg.bus, "actor", run_id)  # the run's actor certificate, the run's rules
    observer = open_session(cfg.bus, "observer", run_id)  # reads the services' counters
    outsider_cfg = zenoh_config(BusConfig(hub=None), [], [hub])  # plain TCP to the TLS hub
    outsider_cfg.insert_json5("connect/exit_on_failure", "false")
    outsider = zenoh.open(outsider_cfg)
    served: Counter[str] = Counter()  # what was sent, and the outsider's queries answered
    asked: dict[int, Counter[str]] = {id(insider): Counter(), id(outsider): served}
    bad = _bad_replies(tuple(load_config(REPO / "configs" / "point-insertion.yaml").learner.hidden))
    entities: list[Any] = []
    for session in (insider, outsider):
        answered = asked[id(session)]
        entities += [
            session.liveliness().declare_token(f"{keys.base}/alive/replay/{b}") for b in ("evil", "9")
        ]
        entities += [
            session.declare_queryable(keys.stats("replay", "0"), _answer(bad["stats"], answered, "stats")),
            session.declare_queryable(keys.weights, _answer(bad["weights"], answered, "weights")),
            session.declare_queryable(keys.shard_sample(1), _answer(bad["sample"], answered, "sample")),
            session.declare_queryable(keys.pool_sample, _answer(bad["episodes"], answered, "episodes")),
        ]
    done_pubs = [blocking_publisher(s, keys.done) for s in (insider, outsider)]
    # An actor certificate may publish metrics and pool episodes: these name a worker that never held a
    # token, so the learner and the pool refuse them (the stop rule counts only the run's workers).
    metrics_pub = blocking_publisher(insider, keys.episode_metrics)
    episodes_pub = blocking_publisher(insider, keys.pool_episodes)
    entities += [*done_pubs, metrics_pub, episodes_pub]
    fake_done = Done(reason=f"success_rate 1.0 >= {TARGET}", run_dir=str(cfg.run_dir)).encode()
    seen: dict[str, Counter[str]] = {
        who: Counter() for who in ("replay/0", "replay/1", "pool/0", "0.w0", "0.w1")
    }
    try:
        code = _attack_until_it_ends(
            run, observer, keys, seen, lambda k: k.startswith("rejected"),
            [(pub, fake_done) for pub in done_pubs], (metrics_pub, episodes_pub), served,
        )  # fmt: skip
        assert list(outsider.info.peers_zid()) == []
    finally:
        for e in entities:
            e.undeclare()
        for s in (insider, outsider, observer):
            s.close()
        terminate(run)
    log = (tmp_path / "run.log").read_text(errors="replace")
    assert code == 0, log[-4000:]
    assert "security: mutual TLS, access control" in log, log[:2000]
    run_dir = next(d for d in (tmp_path / "runs").iterdir() if d.is_dir())
    summary = json.loads((run_dir / "summary.json").read_text())
    assert summary["best_success_rate"] >= TARGET and summary["reason"].startswith("success_rate"), summary
    counters = summary["counters"]
    # Nothing of the attacks reached a service, so there was nothing to refuse: no fake Done reached
    # `der run`, no bogus token or reply reached the learner, the shards or the workers.
    # No query reached the outsider. One may reach the insider while Zenoh sets up a new peer's routes
    # (before its declarations, which the rules refuse, are known), but its reply is refused by the
    # asker's rules: no service counted one (the rejected.* counts below and above are 0).
    assert {k: v for k, v in served.items() if k not in ("done", "metrics", "pool")} == {}, served
    assert counters.get("rejected.batch", 0) == 0, counters
    assert served["done"] >= 3 and "the learner did not send" not in log, log[-4000:]
    assert counters.get("rejected.stats_reply", 0) == 0 and counters.get("rejected_liveliness", 0) == 0, (
        counters
    )
    assert not any(k.startswith("errors.") for k in counters), counters
    assert counters.get("rejected.metrics_unknown_worker", 0) > 0, counters
    assert seen["pool/0"]["rejected.not_an_actor"] > 0, seen
    assert all(
        seen[w]["rejected.weights"] == 0 and seen[w]["rejected_liveliness"] == 0 for w in ("0.w0", "0.w1")
    )
    assert all(seen[s]["rejected.pool_reply"] == 0 for s in ("replay/0", "replay/1")), seen
    assert all(seen[who]["replies"] > 0 for who in seen), seen  # the zeros above were read, not missed
    assert "Traceback" not in log, log[-4000:]
