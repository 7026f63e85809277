"""A der run spread over network-namespace hosts (tests/support/netns.py), each service from its own CLI:

    hub:      the pool (listening on the run's well-known endpoint, hub:7447) and the learner
    shard-K:  replay shard K, one host each
    actors:   one actor service with its workers

Every service listens on its own host's address and connects to the pool's endpoint; Zenoh's gossip then
links them to each other directly, as on separate machines. The test's own session (`client()`) sits in
the root namespace on the bridge and reaches every host. With `tls=True` a CA and one certificate per
role are made with the hosts' addresses in them, and names are checked on connect (verify_names).
"""

from __future__ import annotations

import subprocess
import time
from pathlib import Path
from typing import Any

from shared.bus.session import open_session, payload_bytes
from shared.config import RunConfig, load_config
from shared.protocol.keys import Keys
from shared.protocol.messages import Stats, StatsRequest, decode_message
from tests.support.netns import Host, Network
from tests.support.paths import REPO
from tests.support.processes import script, terminate

CONFIG = str(REPO / "configs" / "point-insertion.yaml")
HUB_PORT = 7447


class SpreadRun:
    def __init__(self, net: Network, tmp: Path, run_id: str, sets: list[str], shards: int = 2,
                 tls: bool = False):  # fmt: skip
        self.net, self.tmp, self.run_id, self.tls = net, tmp, run_id, tls
        self.hub = net.host("hub")
        self.shard_hosts = [net.host(f"shard{k}") for k in range(shards)]
        self.actor_host = net.host("actors")
        self.sets = ["bus.hub=null", f"out_dir={tmp / 'runs'}", f"replay.num_shards={shards}", *sets]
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

    @property
    def run_dir(self) -> Path:
        return self.tmp / "runs" / self.run_id

    def _args(self, host: Host, listen_port: int = 0) -> list[str]:
        args = [CONFIG, "--run-id", self.run_id, *[x for s in self.sets for x in ("--set", s)]]
        if self.tls:
            args += ["--certs", str(self.certs)]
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
        n = sum(1 for k in self.logs if k.split("#")[0] == name)
        log = self.tmp / (f"{name}.log" if n == 0 else f"{name}.{n}.log")
        self.logs[name if n == 0 else f"{name}#{n}"] = log
        p = host.start([*cmd, *self._args(host, port), *(extra or [])], log)
        self.procs[name] = p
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
        cfg.bus.listen = [f"{self.proto}/{self.net.gateway}:0"]
        cfg.bus.connect = [self.hub_endpoint]
        return cfg

    def client(self) -> Client:
        return Client(self.cfg())

    def stop_all(self) -> dict[str, int]:
        """SIGTERM every service still running (actor first, the pool last); their exit codes."""
        codes = {}
        order = ["actor", "learner", "replay", "pool"]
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
        self.session.close()
