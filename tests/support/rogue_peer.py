"""A rogue peer of a whole run: bad replies on the services' keys and fake messages, and the counters
that show the services refused them.
"""

from __future__ import annotations

import time
from collections import Counter
from typing import Any

import numpy as np
import zenoh

from shared.bus.session import payload_bytes
from shared.nets import Actor, actor_state_to_bytes_dict
from shared.protocol.keys import Keys
from shared.protocol.messages import (
    EpisodeMetrics,
    SampleBatch,
    Stats,
    StatsRequest,
    Weights,
    decode_message,
)
from shared.protocol.transitions import PackedColumns
from tests.support.factories import episode_record
from tests.support.processes import terminate

OBS, ACT, WIDTH = 13, 6, 2 * 13 + 6 + 3  # point-insertion; a packed row's width

TARGET = 0.8
# The target is checked as each iteration closes: iterations of 5 s (the config's 10) end the run up to 5 s
# sooner once it is met, each still over about 1,500 env steps (15-30 episodes, min_episodes is 10).
ITERATION = "learner.min_iter_time_s=5"


def _bad_replies(hidden: tuple[int, ...]) -> dict[str, list[bytes]]:
    rows = np.zeros((256, WIDTH), np.float32)
    rows[:, WIDTH - 2] = 0.5  # done must be 0 or 1
    batch = SampleBatch(
        shard_id=1, indices=np.arange(256), uids=np.arange(256), weights=np.ones(256, np.float32),
        source=np.zeros(256, np.uint8), columns=PackedColumns(rows, OBS),
    ).encode()  # fmt: skip
    episode = episode_record(sender="rogue", action=np.full((10, ACT), 4.0, np.float32))
    weights = Weights(
        incarnation="0000000000000bad", version=2**62, arrays={"x": np.zeros(3, np.float32)}, obs_count=1,
        obs_mean=np.zeros(OBS), obs_m2=np.zeros(OBS), obs_clip=5.0,
    ).encode()  # fmt: skip
    # Weights that pass every check, of a version no learner reaches, under a made-up incarnation.
    huge = Weights(
        incarnation="00000000000000ff", version=2**62 - 1,
        arrays=actor_state_to_bytes_dict(Actor(OBS, ACT, hidden)), obs_count=1, obs_mean=np.zeros(OBS),
        obs_m2=np.zeros(OBS), obs_clip=5.0,
    ).encode()  # fmt: skip
    return {
        "stats": [b"\xc1", Stats(role="replay", instance="0", data={"shard": {"size": -7}}).encode()],
        "weights": [b"\xc1", weights, huge],
        "sample": [b"\xc1", batch],
        "episodes": [b"\xc1", episode],
    }


def _fake_metrics() -> bytes:
    """Successful metrics in the name of a worker that never held a token."""
    return EpisodeMetrics(
        actor_id="rogue", worker=0, episode_id=1, episode_return=10.0, length=20, success=True,
        policy_version=1, obs_count=0, obs_mean=np.zeros(OBS), obs_m2=np.zeros(OBS),
    ).encode()  # fmt: skip


def _send_fakes(metrics_pub: Any, episodes_pub: Any, served: Counter) -> None:
    """20 fake successful metrics and one well-formed pool episode of that worker."""
    for _ in range(20):
        metrics_pub.put(_fake_metrics())
    served["metrics"] += 20
    served["pool"] += 1
    episodes_pub.put(episode_record(sender="rogue.w0", seq=served["pool"]))


def _read_counters(session: zenoh.Session, keys: Keys, seen: dict[str, Counter[str]], wanted: Any) -> None:
    """The services' counters whose names `wanted` takes, the highest seen (they end with the run), and
    how many stats replies came (`replies`)."""
    for who in seen:
        role, inst = ("worker", who) if ".w" in who else who.split("/")
        data = _stats(session, keys, role, inst)
        seen[who]["replies"] += bool(data)
        for k, v in data.items():
            if isinstance(v, int) and wanted(k):
                seen[who][k] = max(seen[who][k], v)


def _attack_until_it_ends(
    run: Any, session: zenoh.Session, keys: Keys, seen: dict[str, Counter[str]], wanted: Any,
    done: list[tuple[Any, bytes]], fakes: tuple[Any, Any], served: Counter,
) -> int:  # fmt: skip
    """Every 2 s until `der run` ends (480 s at most): read the counters, publish the fake Done messages
    and the fake metrics and episodes. Returns its exit code."""
    deadline = time.monotonic() + 480
    while run.poll() is None and time.monotonic() < deadline:
        _read_counters(session, keys, seen, wanted)
        for pub, payload in done:
            pub.put(payload)
        served["done"] += 1
        _send_fakes(*fakes, served)
        time.sleep(2.0)
    code = run.poll()
    if code is None:
        code, _ = terminate(run)
    return code


def _answer(payloads: list[bytes], served: Counter, name: str) -> Any:
    def answer(q: zenoh.Query) -> None:
        q.reply(q.key_expr, payloads[served[name] % len(payloads)])
        served[name] += 1
        q.drop()

    return answer


def _stats(session: zenoh.Session, keys: Keys, role: str, instance: str) -> dict[str, Any]:
    """A service's own stats reply (the rogue's are on other keys), or {}."""
    for r in session.get(keys.stats(role, instance), payload=StatsRequest().encode(), timeout=2.0):
        if r.ok is not None:
            try:
                msg = decode_message(payload_bytes(r.ok), (Stats,))
            except ValueError:
                continue
            if msg.role == role and msg.instance == instance and "uptime_s" in msg.data:  # not the rogue's
                return msg.data
    return {}
