"""A der run spread over network-namespace hosts (tests/support/netns.py), each service from its own CLI:

    hub:      the pool (listening on the run's well-known endpoint, hub:7447) and the learner
              (with router=True: a `der router` on hub:7447, every service its client)
    shard-K:  replay shard K, one host each
    actors:   one actor service with its workers

Every service listens on its own host's address and connects to the pool's endpoint; Zenoh's gossip then
links them to each other directly, as on separate machines. The test's own session (`client()`) sits in
the root namespace on the bridge and reaches every host. With `tls=True` a CA and one certificate per
role are made with the hosts' addresses in them, and names are checked on connect (verify_names).
"""

from __future__ import annotations

import contextlib
import subprocess
import sys
import time
from pathlib import Path
from typing import Any

import zenoh

from shared.bus.session import open_session, payload_bytes
from shared.config import RunConfig, load_config
from shared.protocol.keys import Keys
from shared.protocol.messages import Stats, StatsRequest, decode_message
from tests.support.netns import Host, Network
from tests.support.paths import REPO
from tests.support.processes import script, terminate
from tests.support.waiting import wait_for

CONFIG = str(REPO / "configs" / "point-insertion.yaml")
HUB_PORT = 7447  # the pool's, or with a router the router's
PROXY_PORT = 7448  # the delay proxy in front of the router


class SpreadRun:
    """The hosts and service processes of one run. `router=True`: a `der router` on the hub host, every
    service a client of it (one link each) instead of a peer of every other; `delay_ms` (with the router)
    puts a proxy that delays each direction by that much between every client and the router
    (tests/support/delay_proxy.py); `loss` drops that share of the packets arriving at every host
    (iptables' statistic match, real packet loss that TCP recovers from)."""

    def __init__(self, net: Network, tmp: Path, run_id: str, sets: list[str], shards: int = 2,
                 tls: bool = False, router: bool = False, delay_ms: float = 0.0,
                 loss: float = 0.0):  # fmt: skip
        if delay_ms and not router:
            raise ValueError("the delay proxy sits in front of the router: delay_ms needs router=True")
        self.net, self.tmp, self.run_id, self.tls, self.router = net, tmp, run_id, tls, router
        self.hub = net.host("hub")
        self.shard_hosts = [net.host(f"shard{k}") for k in range(shards)]
        self.actor_host = net.host("actors")
        self.sets = ["bus.hub=null", f"out_dir={tmp / 'runs'}", f"replay.num_shards={shards}", *sets]
        if router:
            self.sets.append("bus.mode=client")
        self.certs = tmp / "certs"
        if tls:
            from shared.security import certs

            hosts = [h.addr for h in net.hosts.values()] + [net.gateway]
            certs.init(self.certs, hosts=hosts)
            self.sets += ["bus.security.verify_names=true"]
        self.proto = "tls" if tls else "tcp"
        self.hub_endpoint = self.hub.endpoint(HUB_PORT, self.proto)
        self.procs: dict[str, subprocess.Popen] = {}
        self.logs: dict[str, Path] = {}
        self.connect_endpoint = self.hub_endpoint  # where services connect: the hub, or the delay proxy
        if router:
            self._start_router(delay_ms)
        if loss:
            for host in net.hosts.values():
                host.drop_incoming(loss)

    def _start_router(self, delay_ms: float) -> None:
        self.procs["router"] = self._log_start("router", self.hub, [
            script("der"), "router", CONFIG, "--listen", self.hub_endpoint,
            *[x for s in self.sets if s.startswith("bus.lease_ms") for x in ("--set", s)],
        ])  # fmt: skip
        wait_for(lambda: "listening" in self.logs["router"].read_text(), 30, "the router to listen")
        if delay_ms:
            proxy = self.hub.endpoint(PROXY_PORT)
            self.procs["proxy"] = self._log_start("proxy", self.hub, [
                sys.executable, "-m", "tests.support.delay_proxy", "--listen", proxy.split("/", 1)[1],
                "--to", self.hub_endpoint.split("/", 1)[1], "--delay-ms", str(delay_ms),
            ])  # fmt: skip
            wait_for(lambda: "listening" in self.logs["proxy"].read_text(), 30, "the delay proxy to listen")
            self.connect_endpoint = proxy

    def _log_start(self, name: str, host: Host, args: list[str]) -> subprocess.Popen:
        n = sum(1 for k in self.logs if k.split("#")[0] == name)
        log = self.tmp / (f"{name}.log" if n == 0 else f"{name}.{n}.log")
        self.logs[name if n == 0 else f"{name}#{n}"] = log
        return host.start(args, log)

    @property
    def run_dir(self) -> Path:
        return self.tmp / "runs" / self.run_id

    def _args(self, host: Host, listen_port: int = 0) -> list[str]:
        args = [CONFIG, "--run-id", self.run_id, *[x for s in self.sets for x in ("--set", s)]]
        if self.tls:
            args += ["--certs", str(self.certs)]
        if self.router:
            return [*args, "--connect", self.connect_endpoint]
        args += ["--listen", host.endpoint(listen_port, self.proto)]
        if listen_port != HUB_PORT:
            args += ["--connect", self.hub_endpoint]
        return args

    def start(self, name: str, extra: list[str] | None = None) -> subprocess.Popen:
        """Start one service by name: pool, learner, replay-K, actor."""
        if name == "pool":
            host, cmd, port = self.hub, [script("der-pool")], HUB_PORT
        elif name == "learner":
            host, cmd, port = self.hub, [script("der-learner")], 0
        elif name.startswith("replay-"):
            k = int(name.split("-")[1])
            host, cmd, port = self.shard_hosts[k], [script("der-replay"), "--shard-id", str(k)], 0
        elif name == "actor":
            host, cmd, port = self.actor_host, [script("der-actor")], 0
        else:
            raise ValueError(name)
        p = self._log_start(name, host, [*cmd, *self._args(host, port), *(extra or [])])
        self.procs[name] = p
        return p

    def start_actor(self, actor_id: str, extra: list[str] | None = None) -> subprocess.Popen:
        """One more actor, on a host of its own made now (the run's actors joining mid-run)."""
        host = self.net.host(f"act-{actor_id}")
        args = [script("der-actor"), *self._args(host), "--actor-id", actor_id, *(extra or [])]
        p = self._log_start(f"actor-{actor_id}", host, args)
        self.procs[f"actor-{actor_id}"] = p
        return p

    def start_all(self, actor_extra: list[str] | None = None) -> None:
        self.start("pool")
        for k in range(len(self.shard_hosts)):
            self.start(f"replay-{k}")
        self.start("learner")
        self.start("actor", actor_extra)

    def log_tail(self, name: str, n: int = 3000) -> str:
        path = self.logs.get(name)
        return f"--- {name} ---\n{path.read_text()[-n:]}" if path and path.exists() else f"(no log of {name})"

    def all_logs(self, n: int = 2000) -> str:
        return "\n".join(self.log_tail(k, n) for k in self.logs)

    def cfg(self) -> RunConfig:
        """The run's config as the test's session uses it: it listens on the bridge, connects to the hub."""
        sets = [*self.sets, f"run_id={self.run_id}"]
        if self.tls:
            sets += ["bus.security.tls=true", f"bus.security.certs_dir={self.certs}"]
        cfg = load_config(CONFIG, sets)
        cfg.bus.listen = [] if self.router else [f"{self.proto}/{self.net.gateway}:0"]
        cfg.bus.connect = [self.hub_endpoint]  # the router itself, not through the delay proxy
        return cfg

    def client(self) -> Client:
        return Client(self.cfg())

    def stop_all(self) -> dict[str, int]:
        """SIGTERM every service still running (actor first, the pool last); their exit codes."""
        codes = {}
        order = ["actor", "learner", "replay", "pool", "proxy", "router"]
        for name in sorted(self.procs, key=lambda n: order.index(n.split("-")[0])):
            codes[name], _ = terminate(self.procs[name], within_s=15)
        return codes


class Client:
    """The test's session in the root namespace: stats and liveliness queries."""

    def __init__(self, cfg: RunConfig):
        self.keys = Keys(cfg.run_id)
        self.session = open_session(cfg.bus, "observer", cfg.run_id)

    def stats(self, role: str, instance: str, within_s: float = 30.0) -> dict[str, Any] | None:
        """The service's stats, asked again until `within_s` has passed. For some seconds after a peer's
        link is lost, Zenoh's queries to the others may wait out their timeout unanswered (seen here:
        2-12 s after a partition with a 2 s lease), so one timed-out query is no sign of a dead service."""
        deadline = time.monotonic() + within_s
        while True:
            for reply in self.session.get(self.keys.stats(role, instance), payload=StatsRequest().encode(),
                                          timeout=3.0):  # fmt: skip
                if reply.ok is not None:
                    return decode_message(payload_bytes(reply.ok), (Stats,)).data
            if time.monotonic() >= deadline:
                return None

    def alive(self, role: str, instance: str) -> bool:
        replies = list(self.session.liveliness().get(self.keys.alive(role, instance), timeout=2.0))
        return any(r.ok is not None for r in replies)

    def close(self) -> None:
        # Closing waits on every link; one to a host still cut off may time out. Never mask a test's error.
        with contextlib.suppress(zenoh.ZError):
            self.session.close()
