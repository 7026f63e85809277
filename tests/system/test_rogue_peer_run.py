"""`der run` reaches its success target while a rogue peer on its Zenoh network (security off, the loopback
default) declares bogus shard tokens, answers the services' stats, weights, sample and pool queries
with malformed replies and publishes fake Done messages; each attack is refused and counted by the
service it aimed at (issue 8, part 1). It also answers the weights queries with well-formed weights of
version 2^62-1 under a made-up learner incarnation, and publishes successful episode metrics and
well-formed pool episodes in the name of a worker that never held a token (issue 8, part 4).
The attacks one by one are in tests/integration/test_rogue_peer.py and test_signal_integrity.py."""

from __future__ import annotations

import json
import os
import time
from collections import Counter
from typing import Any

import pytest

from shared.bus.session import blocking_publisher, open_session
from shared.config import load_config
from shared.protocol.keys import Keys
from shared.protocol.messages import (
    Done,
    Progress,
)
from tests.support.paths import REPO
from tests.support.processes import script, start, terminate
from tests.support.rogue_peer import ITERATION, TARGET, _answer, _attack_until_it_ends, _bad_replies
from tests.support.waiting import free_port

pytestmark = pytest.mark.system


def test_der_run_reaches_its_target_while_a_rogue_peer_attacks(tmp_path) -> None:
    port, run_id = free_port(), f"rogue{os.getpid()}"
    hub = f"tcp/127.0.0.1:{port}"
    run = start([
        script("der"), "run", str(REPO / "configs" / "point-insertion.yaml"), "--out", str(tmp_path),
        "--set", f"bus.hub={hub}", "--set", f"run_id={run_id}", "--set", f"stop.success_rate={TARGET}",
        "--set", "stop.time_s=420", "--set", ITERATION,
    ], tmp_path / "run.log")  # fmt: skip
    time.sleep(3.0)  # `der run` takes the hub; the rogue connects to it
    cfg = load_config(None, [f"run_id={run_id}", f"bus.hub={hub}", f"out_dir={tmp_path}"])
    keys = Keys(run_id)
    session = open_session(cfg.bus)
    served: Counter[str] = Counter()
    bad = _bad_replies(tuple(load_config(REPO / "configs" / "point-insertion.yaml").learner.hidden))
    entities: list[Any] = [
        session.liveliness().declare_token(f"{keys.base}/alive/replay/{b}") for b in ("evil", "9", "01")
    ]
    entities += [
        session.declare_queryable(keys.stats("replay", "0"), _answer(bad["stats"], served, "stats")),
        session.declare_queryable(keys.weights, _answer(bad["weights"], served, "weights")),
        session.declare_queryable(keys.shard_sample(1), _answer(bad["sample"], served, "sample")),
        session.declare_queryable(keys.pool_sample, _answer(bad["episodes"], served, "episodes")),
    ]
    done_pub = blocking_publisher(session, keys.done)  # fake Done: `der run` must not stop on one
    fake_done = [Done(reason=f"success_rate 1.0 >= {TARGET}", run_dir=str(cfg.run_dir)).encode(),
                 Done(reason="stopped", run_dir="/elsewhere").encode()]  # fmt: skip
    entities.append(done_pub)
    # Progress rows `der run` cannot show (it must refuse them, say so, and go on printing the real ones).
    progress_pub = blocking_publisher(session, keys.progress)
    fake_progress = [Progress(row={"iteration": "evil", "time_s": 1.0}).encode(), b"\x93not-msgpack"]
    entities.append(progress_pub)
    # Successful metrics and well-formed pool episodes in the name of a worker that never held a token.
    metrics_pub, episodes_pub = (
        blocking_publisher(session, keys.episode_metrics),
        blocking_publisher(session, keys.pool_episodes),
    )
    entities += [metrics_pub, episodes_pub]
    seen: dict[str, Counter[str]] = {
        who: Counter() for who in ("replay/0", "replay/1", "pool/0", "0.w0", "0.w1")
    }
    try:
        code = _attack_until_it_ends(
            run, session, keys, seen,
            lambda k: k.startswith("rejected") or k in ("acked", "sent", "weights_version", "weights_taken"),
            [(done_pub, d) for d in fake_done] + [(progress_pub, p) for p in fake_progress],
            (metrics_pub, episodes_pub), served,
        )  # fmt: skip
    finally:
        for e in entities:
            e.undeclare()
        session.close()
        terminate(run)
    log = (tmp_path / "run.log").read_text(errors="replace")
    # On a failure, the workers' weights versions say whether they were kept from the learner's weights.
    assert code == 0, (log[-4000:], seen)
    run_dir = next(d for d in tmp_path.iterdir() if d.is_dir())
    summary = json.loads((run_dir / "summary.json").read_text())
    assert summary["best_success_rate"] >= TARGET and summary["reason"].startswith("success_rate"), summary
    counters = summary["counters"]
    assert counters.get("rejected.stats_reply", 0) > 0 and counters.get("rejected.batch", 0) > 0, counters
    # every fake metric that reached the learner was refused (the last ones may still be held at its end)
    assert 0 < counters.get("rejected.metrics_unknown_worker", 0) <= served["metrics"], (counters, served)
    assert seen["pool/0"]["rejected.not_an_actor"] > 0, seen
    assert not any(k.startswith("errors.") for k in counters), counters
    assert all(served[name] > 0 for name in bad), served  # every attack was tried
    assert max(seen[s]["rejected.pool_reply"] for s in ("replay/0", "replay/1")) > 0, seen
    assert max(seen[w]["rejected.weights"] for w in ("0.w0", "0.w1")) > 0, seen
    assert min(seen[w]["rejected_liveliness"] for w in ("0.w0", "0.w1")) >= 3, seen
    assert "Traceback" not in log, log[-4000:]
    assert served["done"] >= 3 and "the learner did not send" in log, log[-4000:]
    assert "progress message(s) refused" in log and "iter    1 " in log, log[-4000:]
    # der run says in its own output which service refuses (its health poll, issue 36, class 11), and
    # the rogue's stats in shard 0's name never make it stop the run.
    assert "has refused" in log and "can no longer learn" not in log, log[-4000:]
