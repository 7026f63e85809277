"""Security on (issue 8, parts 2 and 3), over real Zenoh on loopback: mutual TLS keeps out every peer
without a certificate of the run's CA, a service whose credentials are refused exits with the reason,
and the access-control rules keep each role to what it may send.
"""

from __future__ import annotations

import contextlib
import json
import shutil
import subprocess
import sys
import threading
import time
from collections.abc import Callable, Iterator
from pathlib import Path

import numpy as np
import pytest
import zenoh

from services.learner.service import LearnerService
from services.pool.service import PoolService
from services.replay.service import ReplayService
from shared.bus.session import open_session, zenoh_config
from shared.config import BusConfig, RunConfig, SecurityConfig
from shared.protocol.keys import Keys
from shared.protocol.messages import Done, PriorityUpdate, SampleBatch, SampleRequest, Weights, WeightsRequest
from shared.security import certs
from shared.security.session import PROVENANCE_ACTOR, SecurityError, secure_endpoint
from shared.spec import run_spec
from tests.support.cluster import (
    client_session,
    make_episode,
    make_fragment,
    query,
    query_one,
    running,
    stats,
    wait_stat,
)
from tests.support.paths import REPO
from tests.support.waiting import wait_for

pytestmark = pytest.mark.integration


@pytest.fixture(scope="module")
def deployment(tmp_path_factory: pytest.TempPathFactory) -> Path:
    d = tmp_path_factory.mktemp("certs")
    certs.init(d)
    return d


@pytest.fixture(scope="module")
def foreign(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """Another deployment's CA and certificates: valid ones, signed by a CA this run does not trust."""
    d = tmp_path_factory.mktemp("foreign")
    certs.init(d)
    return d


def _secure(make_cfg: Callable[..., RunConfig], d: Path, *over: str) -> RunConfig:
    tls = ("bus.security.tls=true", f"bus.security.certs_dir={d}", "bus.security.connect_timeout_s=4")
    return make_cfg(*tls,
                    *over)  # fmt: skip


def _rogue_session(cfg: RunConfig, kind: str, deployment: Path, foreign: Path) -> zenoh.Session:
    """A peer that dials the run's hub without usable credentials; it opens (it does not give up)."""
    assert cfg.bus.hub is not None
    tls_hub = secure_endpoint(cfg.bus.hub, True)
    plain = BusConfig(hub=None, lease_ms=cfg.bus.lease_ms)
    if kind == "plain-tcp":  # plain TCP to the TLS port
        c = zenoh_config(plain, [], [cfg.bus.hub])
    elif kind == "tls-without-client-cert":  # trusts the run's CA, shows no certificate of its own
        c = zenoh_config(plain, [], [tls_hub])
        c.insert_json5("transport/link/tls", json.dumps({"root_ca_certificate": str(deployment / "ca.pem"),
                                                         "verify_name_on_connect": False}))  # fmt: skip
    elif kind == "foreign-ca":  # a valid actor certificate of another deployment
        bus = BusConfig(hub=None, lease_ms=cfg.bus.lease_ms,
                        security=SecurityConfig(tls=True, certs_dir=str(foreign), acl=False))  # fmt: skip
        c = zenoh_config(bus, [], [tls_hub], "actor", cfg.run_id)
    else:
        raise ValueError(kind)
    c.insert_json5("connect/timeout_ms", "2000")
    c.insert_json5("connect/exit_on_failure", "false")
    return zenoh.open(c)


class RogueView:
    """What a peer sees of the run (every key under der/<run>/, liveliness, stats) and what it sends."""

    def __init__(self, session: zenoh.Session, keys: Keys):
        self.session, self.keys = session, keys
        self.heard: list[str] = []  # what reached it from others (its own puts come back locally)
        self.own: set[bytes] = set()
        self._sub = session.declare_subscriber(f"{keys.base}/**", self._on_sample)
        self._live = session.liveliness().declare_subscriber(
            keys.alive_all, lambda s: self.heard.append(str(s.key_expr)), history=True
        )

    def _on_sample(self, sample: zenoh.Sample) -> None:
        if sample.payload.to_bytes() not in self.own:
            self.heard.append(str(sample.key_expr))

    def attack(self, cfg: RunConfig) -> None:
        k = self.keys
        for key, payload in (
            (k.shard_insert(0), b"\x93not a der message"),
            (k.shard_insert(1), make_fragment("rogue", 0).encode()),
            (k.done, Done(reason="stop.success_rate", run_dir=str(cfg.run_dir)).encode()),
        ):
            self.own.add(payload)
            self.session.put(key, payload)

    def answers(self) -> dict[str, int]:
        """Replies it gets to the questions an outsider would ask."""
        s, k = self.session, self.keys
        tokens = [r for r in s.liveliness().get(k.alive_all, timeout=1.0) if r.ok is not None]
        out = {"tokens": len(tokens)}
        for role, inst in (("replay", "0"), ("pool", "0")):
            out[f"stats.{role}"] = sum(r.ok is not None for r in s.get(k.stats(role, inst), timeout=1.0))
        out["samples"] = sum(
            r.ok is not None
            for r in s.get(k.shard_sample(0), payload=SampleRequest(batch_size=8).encode(), timeout=1.0)
        )
        return out

    def close(self) -> None:
        self._sub.undeclare()
        self._live.undeclare()
        self.session.close()


@contextlib.contextmanager
def genuine_traffic(cfg: RunConfig) -> Iterator[list[int]]:
    """An actor-certificate session putting fragments to both shards until the block ends."""
    keys, sent, stop = Keys(cfg.run_id), [0], threading.Event()
    with client_session(cfg, "actor") as session:

        def _send() -> None:
            while not stop.is_set():
                session.put(keys.shard_insert(sent[0] % 2), make_fragment("genuine", sent[0]).encode())
                sent[0] += 1
                stop.wait(0.05)

        th = threading.Thread(target=_send, daemon=True)
        th.start()
        try:
            yield sent
        finally:
            stop.set()
            th.join(5)


def _stored_from(session: zenoh.Session, keys: Keys, shard: int, sender: str) -> int:
    senders = stats(session, keys, "replay", str(shard))["senders"]
    return sum(n for key, n in senders.items() if key.split("/")[0] == sender)


def test_a_rogue_without_credentials_gets_no_data_and_reaches_no_service(
    make_cfg: Callable[..., RunConfig], deployment: Path, foreign: Path
) -> None:
    """Three outsiders (plain TCP, TLS without a client certificate, another CA's certificate) watch the
    run and attack it while genuine experience flows: none of them sees a key, a token, a stats reply or a
    sample, and no service counts a single message from them. An insider with the run's actor certificate
    doing the same is seen and counted, so the counters would have shown the outsiders' messages."""
    cfg = _secure(make_cfg, deployment)
    spec, keys = run_spec(cfg), Keys(cfg.run_id)
    services = [PoolService(cfg, spec), ReplayService(cfg, spec, 0), ReplayService(cfg, spec, 1)]
    with client_session(cfg) as session, running(session, cfg, services), genuine_traffic(cfg) as sent:
        rogues = {kind: RogueView(_rogue_session(cfg, kind, deployment, foreign), keys)
                  for kind in ("plain-tcp", "tls-without-client-cert", "foreign-ca")}  # fmt: skip
        try:
            for rogue in rogues.values():
                rogue.attack(cfg)
            views = {kind: rogue.answers() for kind, rogue in rogues.items()}
            wait_for(lambda: sent[0] >= 20, 10.0, what="genuine fragments sent")
            time.sleep(0.5)
            for kind, rogue in rogues.items():
                assert views[kind] == {"tokens": 0, "stats.replay": 0, "stats.pool": 0, "samples": 0}, kind
                assert rogue.heard == [], (kind, rogue.heard[:5])
                assert list(rogue.session.info.peers_zid()) == [], kind
            for shard in (0, 1):
                s = stats(session, keys, "replay", str(shard))
                assert s.get("rejected", 0) == 0, s
                assert _stored_from(session, keys, shard, "rogue") == 0
                assert _stored_from(session, keys, shard, "genuine") > 0
        finally:
            for rogue in rogues.values():
                rogue.close()
        # The control: the same attack from a session with the run's actor certificate reaches the shards.
        with client_session(cfg, "actor") as insider_session:
            insider = RogueView(insider_session, keys)
            time.sleep(0.5)
            insider.attack(cfg)
            wait_stat(
                session, keys, "replay", "0", lambda d: d.get("rejected", 0) >= 1, what="garbage counted"
            )
            wait_for(lambda: _stored_from(session, keys, 1, "rogue") == 1, 10.0, what="insider's fragment")
            insider._sub.undeclare()
            insider._live.undeclare()


def _service_cli(cfg: RunConfig, certs_dir: Path, *extra: str) -> subprocess.CompletedProcess[str]:
    cmd = [sys.executable, "-m", "services.replay", "--run-id", cfg.run_id, "--shard-id", "0",
           "--certs", str(certs_dir), "--set", f"bus.hub={cfg.bus.hub}", "--set", f"out_dir={cfg.out_dir}",
           "--set", "bus.security.connect_timeout_s=3", "--set", "replay.capacity_total=20000",
           *extra]  # fmt: skip
    return subprocess.run(cmd, cwd=REPO, capture_output=True, text=True, timeout=60)


def _last_error(proc: subprocess.CompletedProcess[str]) -> str:
    errors = [ln for ln in proc.stderr.splitlines() if ln.startswith("error: ")]
    assert errors, proc.stderr[-2000:]
    return errors[-1]


def test_a_service_whose_certificate_is_refused_exits_with_the_reason(
    make_cfg: Callable[..., RunConfig], deployment: Path, foreign: Path, tmp_path: Path
) -> None:
    """A shard with another CA's certificates, one with the run's CA file but a certificate the run's CA
    never signed, and one holding another role's certificate: each exits 1 with a line saying why,
    before it declares anything; the run's services never see it."""
    cfg = _secure(make_cfg, deployment)
    keys = Keys(cfg.run_id)
    mixed = tmp_path / "mixed"  # trusts the run's CA and another, and shows the other's certificate
    mixed.mkdir()
    (mixed / "ca.pem").write_bytes((deployment / "ca.pem").read_bytes() + (foreign / "ca.pem").read_bytes())
    for name in ("replay.pem", "replay.key"):
        shutil.copy(foreign / name, mixed / name)
    unsigned = tmp_path / "unsigned"
    unsigned.mkdir()
    shutil.copy(deployment / "ca.pem", unsigned / "ca.pem")
    for name in ("replay.pem", "replay.key"):
        shutil.copy(foreign / name, unsigned / name)
    wrong_role = tmp_path / "wrong-role"
    wrong_role.mkdir()
    shutil.copy(deployment / "ca.pem", wrong_role / "ca.pem")
    shutil.copy(deployment / "learner.pem", wrong_role / "replay.pem")
    shutil.copy(deployment / "learner.key", wrong_role / "replay.key")
    with client_session(cfg) as session:
        # Refused by the run (exit 1, failed to start), or found wrong by the service's own checks before
        # it starts anything (exit 2, as any bad config).
        refused, checked = "failed to start: SecurityError:", "bus.security.tls:"
        cases = {
            "foreign CA": (foreign, 1, refused, "is not signed by this service's CA"),
            "foreign certificate": (mixed, 1, refused, "refused this service's certificate"),
            "another role's certificate": (wrong_role, 2, checked, "is a certificate for 'learner'"),
            "a certificate its CA did not sign": (unsigned, 2, checked, "is not signed by the CA in"),
        }  # fmt: skip
        for what, (certs_dir, code, kind, reason) in cases.items():
            proc = _service_cli(cfg, certs_dir, "--set", f"out_dir={cfg.out_dir}/{what.replace(' ', '-')}")
            assert proc.returncode == code, (what, proc.returncode, proc.stderr[-2000:])
            line = _last_error(proc)
            assert line.startswith(f"error: der-replay: {kind}"), (what, line)
            assert reason in line, (what, line)
        assert [r for r in session.liveliness().get(keys.alive_all, timeout=1.0) if r.ok is not None] == []


def test_usrpwd_a_wrong_password_is_refused_with_the_reason(
    make_cfg: Callable[..., RunConfig], deployment: Path, tmp_path: Path
) -> None:
    """User/password authentication (no TLS): a shard with the right password joins and is seen; one with a
    wrong password exits 1 saying the hub refused user 'replay'."""
    users = deployment / "users.txt"
    cfg = make_cfg(f"bus.security.usrpwd_file={users}", "bus.security.connect_timeout_s=3")
    spec, keys = run_spec(cfg), Keys(cfg.run_id)
    wrong = tmp_path / "users.txt"
    wrong.write_text(
        "".join(f"{ln.split(':')[0]}:not-the-password\n" for ln in users.read_text().splitlines())
    )
    with client_session(cfg) as session:
        with running(session, cfg, [ReplayService(cfg, spec, 0)]):
            assert stats(session, keys, "replay", "0")["shard"]["size"] >= 0
        cmd = [sys.executable, "-m", "services.replay", "--run-id", cfg.run_id, "--shard-id", "1",
               "--usrpwd", str(wrong), "--set", f"bus.hub={cfg.bus.hub}", "--set", f"out_dir={tmp_path}/o",
               "--set", "bus.security.connect_timeout_s=3",
               "--set", "replay.capacity_total=20000"]  # fmt: skip
        proc = subprocess.run(cmd, cwd=REPO, capture_output=True, text=True, timeout=60)
        assert proc.returncode == 1, proc.stderr[-2000:]
        line = _last_error(proc)
        assert "refused this session" in line and "'replay'" in line, line


def test_access_control_keeps_each_role_to_what_it_may_send(
    make_cfg: Callable[..., RunConfig], deployment: Path
) -> None:
    """With access control on (the default with TLS), a session holding the run's actor certificate
    cannot answer weights queries, publish priorities or publish Done, and one holding the learner's
    certificate cannot insert experience; the same messages from the role that may send them arrive."""
    cfg = _secure(make_cfg, deployment)
    spec, keys = run_spec(cfg), Keys(cfg.run_id)
    services = [ReplayService(cfg, spec, 0), ReplayService(cfg, spec, 1), PoolService(cfg, spec),
                LearnerService(cfg, spec)]  # fmt: skip
    done_heard: list[bytes] = []
    with (
        client_session(cfg) as session,
        running(session, cfg, services),
        client_session(cfg, "actor") as actor,
        client_session(cfg, "actor") as worker,
        client_session(cfg, "learner") as learner,
    ):
        done_sub = session.declare_subscriber(keys.done, lambda s: done_heard.append(s.payload.to_bytes()))
        huge = 2**62 - 1
        fake = Weights(version=huge, incarnation="00000000000000ff", arrays={}, obs_count=0,
                       obs_mean=np.zeros(spec.obs_dim),
                       obs_m2=np.zeros(spec.obs_dim), obs_clip=5.0)  # fmt: skip
        asked: list[int] = []

        def answer(q: zenoh.Query) -> None:
            asked.append(1)
            q.reply(q.key_expr, fake.encode())
            q.drop()

        rogue_weights = actor.declare_queryable(keys.weights, answer)
        try:
            time.sleep(0.5)
            # An actor's fragment is stored; the learner's is not.
            actor.put(keys.shard_insert(0), make_fragment("by-actor", 0, rows=40).encode())
            learner.put(keys.shard_insert(0), make_fragment("by-learner", 0, rows=40).encode())
            wait_for(
                lambda: _stored_from(session, keys, 0, "by-actor") == 1, 10.0, what="the actor's fragment"
            )
            # Priorities: the actor's update never reaches the shard, the learner's does.
            batch = query_one(learner, keys.shard_sample(0), SampleRequest(batch_size=16))
            assert isinstance(batch, SampleBatch), batch
            idx, first = np.unique(batch.indices, return_index=True)
            upd = PriorityUpdate(shard_id=0, indices=idx, uids=batch.uids[first],
                                 priorities=np.full(len(idx), 3.0, dtype=np.float32))  # fmt: skip
            actor.put(keys.shard_priorities(0), upd.encode())
            actor.put(keys.done, Done(reason="stop.success_rate", run_dir=str(cfg.run_dir)).encode())
            # A worker (actor certificate) asking for weights hears the learner only.
            replies = [
                m
                for m in query(worker, keys.weights, WeightsRequest(), timeout=3.0)
                if isinstance(m, Weights)
            ]
            assert replies, "the learner's weights reply did not arrive"
            time.sleep(1.0)
            s0 = stats(session, keys, "replay", "0")
            assert s0.get("priorities_applied", 0) == 0 and s0.get("priorities_stale", 0) == 0, s0
            assert _stored_from(session, keys, 0, "by-learner") == 0
            assert done_heard == [], "an actor's Done reached the observer"
            assert all(m.version != huge for m in replies), "a worker took the actor's weights reply"
            assert asked == [], "a weights query reached a queryable declared by an actor certificate"
            learner.put(keys.shard_priorities(0), upd.encode())
            wait_stat(session, keys, "replay", "0", lambda d: d.get("priorities_applied", 0) == len(idx),
                      what="the learner's priorities applied")  # fmt: skip
            learner.put(keys.done, Done(reason="test", run_dir=str(cfg.run_dir)).encode())
            wait_for(lambda: done_heard, 5.0, what="the learner's Done")
        finally:
            rogue_weights.undeclare()
            done_sub.undeclare()


def test_a_session_with_security_on_and_no_certificates_fails_before_opening(tmp_path: Path) -> None:
    """Missing files are named; nothing is opened."""
    bus = BusConfig(hub=None, security=SecurityConfig(tls=True, certs_dir=str(tmp_path / "none")))
    with pytest.raises(SecurityError, match=r"CA certificate .*ca\.pem not found"):
        open_session(bus, "replay", "r")


def test_pool_episodes_carry_their_provenance_and_a_secured_shard_refuses_unauthenticated_ones(
    make_cfg: Callable[..., RunConfig], deployment: Path
) -> None:
    """The pool stamps every episode it admits with how it knew the sender (EpisodeRecord.provenance),
    whatever the sender wrote there. An episode a pool admitted with security off ('none'), restored
    after the run turned TLS on, is refused by the secured shards' DER refresh; an actor certificate's
    episode ('mtls-acl:actor') enters their demo zones."""
    refresh = ("der.refresh_interval=null", "der.refresh_interval_s=0.2")
    plain = make_cfg(*refresh)
    spec, keys = run_spec(plain), Keys(plain.run_id)
    with client_session(plain) as session, running(session, plain, [PoolService(plain, spec)]):
        token = session.liveliness().declare_token(keys.alive("worker", "old.w0"))
        time.sleep(0.3)
        forged = make_episode("old.w0", 0, provenance=PROVENANCE_ACTOR)  # a sender's claim counts for nothing
        session.put(keys.pool_episodes, forged.encode())
        s = wait_stat(
            session, keys, "pool", "0", lambda d: d.get("episodes_received", 0) == 1, what="admitted"
        )
        assert s["provenance"] == "none", s
        token.undeclare()
    secure = _secure(make_cfg, deployment, f"run_id={plain.run_id}", f"out_dir={plain.out_dir}", *refresh)
    services = [PoolService(secure, spec, restore=True), ReplayService(secure, spec, 0)]
    with client_session(secure) as session, running(session, secure, services):
        s = wait_stat(session, keys, "replay", "0", lambda d: d.get("rejected.pool_provenance", 0) >= 2,
                      what="the restored episode refused")  # fmt: skip
        assert s["shard"]["zone_by_source"]["pool_demo"] == 0, s
        with client_session(secure, "actor") as actor:
            token = actor.liveliness().declare_token(keys.alive("worker", "new.w0"))
            time.sleep(0.5)
            actor.put(keys.pool_episodes, make_episode("new.w0", 0, provenance="none").encode())
            p = wait_stat(
                session, keys, "pool", "0", lambda d: d["episodes"] == 2, what="the actor's episode"
            )
            assert p["provenance"] == PROVENANCE_ACTOR, p
            wait_stat(session, keys, "replay", "0", lambda d: d["shard"]["zone_by_source"]["pool_demo"] > 0,
                      what="the actor's episode in the zone")  # fmt: skip
            token.undeclare()
