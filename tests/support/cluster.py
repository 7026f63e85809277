"""Helpers of the integration tests: real Zenoh sessions on loopback, services in threads.

Every test gets its own hub port and run id, so runs never see each other. The test-side client
session opens first and therefore holds the hub endpoint; services connect to it, so stopping any
one service never takes the hub away from the others.
"""

from __future__ import annotations

import contextlib
import itertools
import os
import threading
import time
from collections.abc import Callable, Iterator
from dataclasses import dataclass
from typing import Any

import numpy as np
import zenoh

from shared.bus.session import open_session, payload_bytes
from shared.config import RunConfig, load_config
from shared.protocol.keys import Keys
from shared.protocol.messages import (
    EpisodeMetrics,
    EpisodeRecord,
    ExperienceFragment,
    Message,
    StatsRequest,
    decode_message,
)
from shared.protocol.messages import Stats as StatsMsg
from shared.protocol.transitions import empty_columns
from tests.support.waiting import free_port, wait_for

OBS_DIM, ACT_DIM = 13, 6  # point-insertion


_run_counter = itertools.count()


# Small, quiet defaults: no training, no iteration closing, no DER refresh during a test.
BASE_OVERRIDES = [
    "replay.num_shards=2",
    "replay.capacity_total=20000",
    "learner.learning_starts=1000000000",
    "learner.min_iter_time_s=1000",
    "bus.lease_ms=2000",
]


def new_cfg(out_dir: Any, *overrides: str) -> RunConfig:
    """A run config with a fresh hub port, a unique run id and out_dir, plus overrides."""
    run_id = f"it-{os.getpid()}-{next(_run_counter)}-{int(time.time() * 1000) % 100000}"
    return load_config(
        None,
        [
            f"run_id={run_id}",
            f"bus.hub=tcp/127.0.0.1:{free_port()}",
            f"out_dir={out_dir}",
            *BASE_OVERRIDES,
            *overrides,
        ],
    )


@contextlib.contextmanager
def client_session(cfg: RunConfig, role: str = "observer") -> Iterator[zenoh.Session]:
    """A test-side session; with bus.security on it shows the certificate of `role` (default: observer,
    which may watch liveliness and query stats)."""
    session = open_session(cfg.bus, role, cfg.run_id)
    try:
        yield session
    finally:
        session.close()


# ---- queries ---------------------------------------------------------------------------------------
@dataclass
class QueryError:
    """A query reply that was an error (e.g. b'Timeout')."""

    payload: bytes


def query(
    session: zenoh.Session, key: str, payload: bytes | Message | None, timeout: float = 3.0
) -> list[Message | QueryError]:
    """Send one query (no consolidation) and return every reply, decoded."""
    if isinstance(payload, Message):
        payload = payload.encode()
    kw: dict[str, Any] = {} if payload is None else {"payload": payload}
    replies = session.get(
        key,
        target=zenoh.QueryTarget.ALL,
        timeout=timeout,
        consolidation=zenoh.QueryConsolidation(zenoh.ConsolidationMode.NONE),
        **kw,
    )
    out: list[Message | QueryError] = []
    for r in replies:
        if r.ok is not None:
            out.append(decode_message(payload_bytes(r.ok), tuple(Message.registry.values())))
        else:
            out.append(QueryError(payload_bytes(r.err)))
    return out


def query_one(
    session: zenoh.Session, key: str, payload: bytes | Message | None, timeout: float = 3.0
) -> Message:
    replies = query(session, key, payload, timeout)
    assert len(replies) == 1, f"expected one reply on {key}, got {replies}"
    assert not isinstance(replies[0], QueryError), f"query {key} failed: {replies[0]}"
    return replies[0]


def stats(session: zenoh.Session, keys: Keys, role: str, instance: str) -> dict[str, Any]:
    msg = query_one(session, keys.stats(role, instance), StatsRequest())
    assert isinstance(msg, StatsMsg), msg
    return msg.data


def wait_stat(
    session: zenoh.Session,
    keys: Keys,
    role: str,
    instance: str,
    pred: Callable[[dict[str, Any]], bool],
    timeout: float = 10.0,
    what: str = "",
) -> dict[str, Any]:
    """Poll a service's stats over the wire until `pred(data)` holds; returns the data."""
    last: dict[str, Any] = {}

    def _check() -> dict[str, Any] | None:
        nonlocal last
        last = stats(session, keys, role, instance)
        return last if pred(last) else None

    try:
        return wait_for(_check, timeout, interval=0.05, what=what)
    except AssertionError as e:
        raise AssertionError(f"{e}; last stats of {role}/{instance}: {last}") from None


# ---- services --------------------------------------------------------------------------------------
def alive(session: zenoh.Session, keys: Keys, role: str, instance: str) -> bool:
    replies = list(session.liveliness().get(keys.alive(role, instance), timeout=1.0))
    return any(r.ok is not None for r in replies)


class Cluster:
    """Services running in threads, each with its own session and stop event."""

    def __init__(self, session: zenoh.Session, keys: Keys):
        self.session = session
        self.keys = keys
        self._running: dict[int, tuple[Any, threading.Thread, threading.Event, list[BaseException]]] = {}

    def start(self, svc: Any, wait: bool = True) -> Any:
        stop = threading.Event()
        errors: list[BaseException] = []

        def _run() -> None:
            try:
                svc.run(stop)
            except BaseException as e:  # surfaced by wait_alive / stop
                errors.append(e)

        th = threading.Thread(target=_run, name=f"{svc.role}-{svc.instance}", daemon=True)
        self._running[id(svc)] = (svc, th, stop, errors)
        th.start()
        if wait:
            self.wait_alive(svc)
        return svc

    def wait_alive(self, svc: Any, timeout: float = 20.0) -> None:
        _, th, _, errors = self._running[id(svc)]

        def _up() -> bool:
            if errors:
                raise errors[0]
            assert th.is_alive(), f"{svc.role}/{svc.instance} exited during start"
            return alive(self.session, self.keys, svc.role, svc.instance)

        wait_for(_up, timeout, interval=0.05, what=f"{svc.role}/{svc.instance} to be alive")

    def stop(self, svc: Any, timeout: float = 10.0) -> float:
        """Set the service's stop event and join it; returns the seconds it took."""
        _, th, stop, errors = self._running.pop(id(svc))
        t0 = time.monotonic()
        stop.set()
        th.join(timeout)
        dt = time.monotonic() - t0
        assert not th.is_alive(), f"{svc.role}/{svc.instance} still running {timeout} s after stop"
        if errors:
            raise errors[0]
        return dt

    def stop_all(self) -> None:
        for _, _, stop, _ in self._running.values():
            stop.set()
        first: BaseException | None = None
        for svc in [v[0] for v in self._running.values()]:
            try:
                self.stop(svc)
            except BaseException as e:
                first = first or e
        if first is not None:
            raise first


@contextlib.contextmanager
def running(session: zenoh.Session, cfg: RunConfig, services: list[Any]) -> Iterator[Cluster]:
    """Start `services` in threads, wait until each is alive, stop and join them all on exit."""
    cluster = Cluster(session, Keys(cfg.run_id))
    try:
        for svc in services:
            cluster.start(svc, wait=False)
        for svc in services:
            cluster.wait_alive(svc)
        yield cluster
    finally:
        cluster.stop_all()


# ---- valid messages --------------------------------------------------------------------------------
def fragment_columns(rows: int, obs_dim: int = OBS_DIM, act_dim: int = ACT_DIM, tag: float = 0.0) -> dict:
    c = empty_columns(obs_dim, act_dim, rows)
    c["reward"][:] = tag + np.arange(rows, dtype=np.float32)
    c["obs"][:] = 0.1
    c["next_obs"][:] = 0.2
    c["action"][:] = 0.3
    c["discount"][:] = 0.99
    return c


TEST_INCARNATION = "00000000000000aa"


def make_fragment(
    sender: str, seq: int, rows: int = 10, incarnation: str = TEST_INCARNATION, **col_kw: Any
) -> ExperienceFragment:
    return ExperienceFragment(
        sender=sender, incarnation=incarnation, seq=seq, worker=0, policy_version=1,
        columns=fragment_columns(rows, **col_kw),
    )  # fmt: skip


def make_episode(
    sender: str, seq: int, steps: int = 10, obs_dim: int = OBS_DIM, act_dim: int = ACT_DIM, **kw: Any
) -> EpisodeRecord:
    fields: dict[str, Any] = dict(
        sender=sender,
        incarnation=TEST_INCARNATION,
        seq=seq,
        actor_id="test",
        worker=0,
        episode_id=seq,
        policy_version=1,
        seed=seq,
        obs=np.full((steps + 1, obs_dim), 0.5, dtype=np.float32),
        action=np.zeros((steps, act_dim), dtype=np.float32),
        reward=np.ones(steps, dtype=np.float32),
        terminated=True,
        truncated=False,
        success=True,
    )
    fields.update(kw)
    return EpisodeRecord(**fields)


def make_metrics(episode_id: int = 0, length: int = 10, obs_dim: int = OBS_DIM, **kw: Any) -> EpisodeMetrics:
    fields: dict[str, Any] = dict(
        actor_id="test",
        worker=0,
        episode_id=episode_id,
        episode_return=1.5,
        length=length,
        success=False,
        policy_version=1,
        obs_count=length,
        obs_mean=np.zeros(obs_dim, dtype=np.float64),
        obs_m2=np.ones(obs_dim, dtype=np.float64),
    )
    fields.update(kw)
    return EpisodeMetrics(**fields)
