"""What `der run` says about its services' health, in its own output, not only in their logs.

Every HEALTH_POLL_S, `der run` asks every service and worker of the run for its stats (`StatsPoller`,
one query with every reply kept) and feeds them to `HealthWatch`, which is pure (stats in, findings out):
- a service whose refused messages (`rejected`) grew by `stop.rejected_warn` since it was last said is
  named with its counts by kind (`rejected.insert`, ...): a warning;
- a worker that has not taken the learner's weights for `stop.weights_refused_s` although the learner
  has newer ones (it refuses them: `rejected.weights`) is named: a warning; when every live worker is
  so, the run can no longer learn and it stops with exit 1 and that reason.
"""

from __future__ import annotations

import math
import threading
from dataclasses import dataclass
from typing import Any

HEALTH_POLL_S = 5.0
POLL_TIMEOUT_S = 2.0


@dataclass(frozen=True)
class Finding:
    fatal: bool  # True: the run can no longer learn, and stops
    text: str


def _int(d: dict[str, Any], key: str) -> int:
    v = d.get(key)
    return int(v) if isinstance(v, int) and not isinstance(v, bool) and v >= 0 else 0


def _num(d: dict[str, Any], key: str) -> float | None:
    v = d.get(key)
    if isinstance(v, bool) or not isinstance(v, int | float) or not math.isfinite(v):
        return None
    return float(v)


class HealthWatch:
    """Fed the run's stats (service name "role/instance" -> its stats) at each poll; returns findings."""

    def __init__(self, weights_refused_s: float | None, rejected_warn: int):
        self.weights_refused_s = weights_refused_s
        self.rejected_warn = rejected_warn
        self._said_rejected: dict[str, int] = {}  # service -> its `rejected` when last said
        self._said_stale: set[str] = set()  # workers said to refuse the weights (until they take some)
        self._refused_when_fine: dict[str, int] = {}  # worker -> its rejected.weights when last fine

    def observe(self, stats: dict[str, dict[str, Any]], complete: bool = True) -> list[Finding]:
        """`complete`: False when some service answered twice, differently (a peer answering in its name,
        StatsPoller.take): then the weights rule, which can stop the run, waits for a clean poll."""
        found = [f for name in sorted(stats) if (f := self._rejections(name, stats[name])) is not None]
        learner = stats.get("learner/0")
        if learner is not None and self.weights_refused_s is not None and complete:
            found += self._weights(learner, {n: s for n, s in stats.items() if n.startswith("worker/")})
        return found

    def _rejections(self, name: str, d: dict[str, Any]) -> Finding | None:
        now, said = _int(d, "rejected"), self._said_rejected.get(name, 0)
        if now < said:  # restarted: its counts start again
            self._said_rejected[name] = said = 0
        if now - said < self.rejected_warn:
            return None
        self._said_rejected[name] = now
        kinds = sorted(((k, _int(d, k)) for k in d if k.startswith("rejected.")), key=lambda kv: -kv[1])
        by = ", ".join(f"{k} {n:,}" for k, n in kinds[:4] if n)
        return Finding(
            False, f"{name} has refused {now:,} messages ({by or 'no kind given'}); its log says why"
        )

    def _weights(self, learner: dict[str, Any], workers: dict[str, dict[str, Any]]) -> list[Finding]:
        """Workers that refuse the learner's weights: behind it, `weights_refused_s` or more since they
        took any (or started), and refusing weights replies since they were last fine."""
        assert self.weights_refused_s is not None  # noqa: S101
        inc, version = learner.get("weights_incarnation"), _int(learner, "weights_version")
        if not workers or version < 1:
            return []
        stale: dict[str, tuple[float, int]] = {}
        for name, w in workers.items():
            age = _num(w, "weights_age_s")
            age = _num(w, "uptime_s") if age is None else age  # one that never took any: since it started
            refused = _int(w, "rejected.weights")
            behind = w.get("weights_incarnation") != inc or _int(w, "weights_version") < version
            if behind and age is not None and age >= self.weights_refused_s:
                if refused > self._refused_when_fine.get(name, 0):
                    stale[name] = (age, refused)
                continue
            self._refused_when_fine[name] = refused
            self._said_stale.discard(name)
        if stale and len(stale) == len(workers):
            oldest = max(a for a, _ in stale.values())
            refused = sum(n for _, n in stale.values())
            return [Finding(True, f"every worker ({len(workers)}) has gone {oldest:.0f} s without taking the "
                            f"learner's weights (v{version}), refusing them (rejected.weights {refused:,} in "
                            "all): the run can no longer learn (stop.weights_refused_s); see the actor's "
                            "log")]  # fmt: skip
        found = []
        for name in sorted(set(stale) - self._said_stale):
            age, refused = stale[name]
            self._said_stale.add(name)
            found.append(Finding(False, f"{name} has gone {age:.0f} s without taking the learner's weights "
                                 f"(v{version}), refusing them (rejected.weights {refused:,}); see the "
                                 "actor's log"))  # fmt: skip
        return found


class StatsPoller:
    """One stats query to every service and worker of a run at a time, its replies collected on Zenoh's
    thread (the callback only appends) and handed over whole by `take` once the query has ended."""

    def __init__(self, session: Any, run_id: str, max_payload_bytes: int):
        self.session, self.base = session, f"der/{run_id}"
        self.key = f"{self.base}/*/*/stats"
        self.max_payload_bytes = max_payload_bytes
        self._replies: list[tuple[str, bytes]] = []  # (key, payload)
        self._done = threading.Event()
        self._asked = False
        self.refused = 0

    def ask(self) -> None:
        import zenoh

        from shared.bus.session import payload_bytes
        from shared.protocol.messages import StatsRequest

        if self._asked:
            return
        self._replies, self._asked = [], True
        self._done.clear()
        replies, done = self._replies, self._done

        def on_reply(r: Any) -> None:
            if r.ok is not None:
                replies.append((str(r.ok.key_expr), payload_bytes(r.ok)))

        every = zenoh.QueryConsolidation(zenoh.ConsolidationMode.NONE)  # every reply, none merged by key
        self.session.get(
            self.key, payload=StatsRequest().encode(), timeout=POLL_TIMEOUT_S, target=zenoh.QueryTarget.ALL,
            consolidation=every, handler=zenoh.handlers.Callback(on_reply, done.set, indirect=False),
        )  # fmt: skip

    def take(self) -> tuple[dict[str, dict[str, Any]], bool] | None:
        """Once the last query has ended: ("role/instance" -> its stats, complete), else None. A reply
        is kept only when it came on the key of the role and instance it names; a name answered twice,
        differently, is left out and the poll is not `complete` (security off, anyone may answer)."""
        from shared.protocol.messages import Stats, decode_message
        from shared.protocol.wire import WireError

        if not self._asked or not self._done.is_set():
            return None
        self._asked = False
        out: dict[str, dict[str, Any]] = {}
        twice: set[str] = set()
        for key, body in self._replies:
            try:
                st = decode_message(body, (Stats,), None, self.max_payload_bytes)
            except (WireError, TypeError, ValueError):
                self.refused += 1
                continue
            name = f"{st.role}/{st.instance}"
            if key != f"{self.base}/{name}/stats":
                self.refused += 1
                continue
            if name in out and out[name] != st.data:
                twice.add(name)
            out[name] = st.data
        for name in twice:
            del out[name]
        self.refused += len(twice)
        return out, not twice
