"""Hosts for the multi-host tests: Linux network namespaces on one bridge, each its own host with its own
address, and the faults a network has: a partition (the host's link set down) and its heal.

    with Network() as net:
        hub = net.host("hub")                  # 10.77.N.1, in namespace der<pid>n<N>-hub
        p = hub.start([script("der-pool"), ...], log)
        net.partition(hub); net.heal(hub)

The test process itself stays in the root namespace, which has an address on the bridge too
(`net.gateway`), so its own Zenoh session reaches every host. Everything is made with `ip` (iproute2)
and needs root; `close()` (or leaving the `with`) kills what still runs in the namespaces and removes them
and the bridge, also after a failed test.
"""

from __future__ import annotations

import contextlib
import itertools
import os
import re
import shutil
import signal
import subprocess
import time
from pathlib import Path
from types import TracebackType

from tests.support.processes import start

_counter = itertools.count()


class NetnsUnavailable(RuntimeError):
    """This machine cannot make network namespaces here (not root, or no iproute2)."""


def _ip(*args: str, check: bool = True) -> subprocess.CompletedProcess[str]:
    p = subprocess.run(["ip", *args], capture_output=True, text=True, timeout=30)
    if check and p.returncode != 0:
        raise RuntimeError(f"ip {' '.join(args)} failed ({p.returncode}): {p.stderr.strip()}")
    return p


def check_available() -> None:
    """Raise NetnsUnavailable with the reason when namespaces cannot be made here."""
    if shutil.which("ip") is None:
        raise NetnsUnavailable("iproute2's `ip` is not installed")
    if os.geteuid() != 0:
        raise NetnsUnavailable("network namespaces need root (run the multihost group as root)")


def _dead(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return True
    except PermissionError:
        return False
    return False


def _forward(bridge: str, op: str) -> None:
    """Let packets cross the bridge from host to host whatever the FORWARD chain says (`-I` adds the rule,
    `-D` removes it). Where dockerd runs, it sets FORWARD's policy to DROP and loads br_netfilter, so
    bridged packets go through that chain: without this no host reaches another (and nothing says so)."""
    if shutil.which("iptables") is None:
        return
    rule = ["FORWARD", "-i", bridge, "-o", bridge, "-j", "ACCEPT"]
    subprocess.run(["iptables", "-w", op, *rule], capture_output=True, timeout=30, check=op == "-I")


def sweep_stale() -> None:
    """Remove the namespaces and bridges of test processes that are gone (killed before their cleanup):
    their names carry the pid that made them (der<pid>n<k>-<host>, dbr<pid>x<k>)."""
    for line in _ip("netns", "list", check=False).stdout.splitlines():
        ns = line.split()[0] if line.split() else ""
        m = re.match(r"der(\d+)n\d+-", ns)
        if m and _dead(int(m.group(1))):
            for pid in _ip("netns", "pids", ns, check=False).stdout.split():
                with contextlib.suppress(ProcessLookupError, ValueError):
                    os.kill(int(pid), signal.SIGKILL)
            _ip("netns", "del", ns, check=False)
    for line in _ip("-o", "link", "show", "type", "bridge", check=False).stdout.splitlines():
        m = re.match(r"\d+: (dbr(\d+)x\d+)[:@]", line)
        if m and _dead(int(m.group(2))):
            _forward(m.group(1), "-D")
            _ip("link", "del", m.group(1), check=False)


class Host:
    """One network namespace on the bridge: its name, address, and the processes started in it."""

    def __init__(self, net: Network, name: str, ns: str, addr: str, veth_host: str):
        self.net = net
        self.name = name
        self.ns = ns
        self.addr = addr
        self.veth_host = veth_host  # the pair's end on the bridge, in the root namespace
        self.procs: list[subprocess.Popen] = []

    def endpoint(self, port: int = 0, proto: str = "tcp") -> str:
        return f"{proto}/{self.addr}:{port}"

    def start(self, args: list[str], log: Path) -> subprocess.Popen:
        """Start a command in this host's namespace (`ip netns exec` execs it: the pid is the command's)."""
        p = start(["ip", "netns", "exec", self.ns, *args], log)
        self.procs.append(p)
        return p

    def drop_incoming(self, share: float) -> None:
        """Lose `share` of the packets that reach this host from the bridge (loopback untouched)."""
        if shutil.which("iptables") is None:
            raise NetnsUnavailable("packet loss needs iptables (apt-get install iptables)")
        cmd = ["ip", "netns", "exec", self.ns, "iptables", "-A", "INPUT", "!", "-i", "lo", "-m", "statistic",
               "--mode", "random", "--probability", f"{share:g}", "-j", "DROP"]  # fmt: skip
        p = subprocess.run(cmd, capture_output=True, text=True, timeout=30)
        if p.returncode != 0:
            raise RuntimeError(f"iptables in {self.ns} failed: {p.stderr.strip()}")

    def dropped_incoming(self) -> int:
        """Packets that drop_incoming's rule has dropped so far."""
        cmd = ["ip", "netns", "exec", self.ns, "iptables", "-L", "INPUT", "-v", "-n", "-x"]
        out = subprocess.run(cmd, capture_output=True, text=True, timeout=30).stdout
        return sum(int(line.split()[0]) for line in out.splitlines() if "statistic" in line)


class Network:
    """A bridge in the root namespace and hosts (namespaces) on it, in subnet 10.77.N.0/24."""

    def __init__(self) -> None:
        check_available()
        sweep_stale()
        n, pid = next(_counter), os.getpid()
        self.tag = f"der{pid}n{n}"
        self.subnet = 10 + (pid * 7 + n) % 240  # third octet: runs side by side rarely collide
        self.bridge = f"dbr{pid}x{n}"
        self._veth = f"v{pid}x{n}"  # + h<k> (the bridge's end) or c<k> (the host's), 15 characters at most
        self.gateway = f"10.77.{self.subnet}.254"
        self.hosts: dict[str, Host] = {}
        self._closed = False
        _ip("link", "add", self.bridge, "type", "bridge")
        try:
            _ip("addr", "add", f"{self.gateway}/24", "dev", self.bridge)
            _ip("link", "set", self.bridge, "up")
            _forward(self.bridge, "-I")
        except BaseException:
            self.close()
            raise

    def host(self, name: str) -> Host:
        """A new namespace with one veth pair to the bridge, its loopback up, address 10.77.N.<k>."""
        k = len(self.hosts) + 1
        ns = f"{self.tag}-{name}"
        addr = f"10.77.{self.subnet}.{k}"
        outer, inner = f"{self._veth}h{k}", f"{self._veth}c{k}"
        _ip("netns", "add", ns)
        host = self.hosts[name] = Host(self, name, ns, addr, outer)
        _ip("link", "add", outer, "type", "veth", "peer", "name", inner)
        _ip("link", "set", inner, "netns", ns)
        _ip("link", "set", outer, "master", self.bridge)
        _ip("link", "set", outer, "up")
        _ip("-n", ns, "addr", "add", f"{addr}/24", "dev", inner)
        _ip("-n", ns, "link", "set", inner, "up")
        _ip("-n", ns, "link", "set", "lo", "up")
        return host

    # ---- faults ------------------------------------------------------------------------------------
    def partition(self, host: Host) -> None:
        """Cut the host off: its link to the bridge goes down, every packet to or from it is lost."""
        _ip("link", "set", host.veth_host, "down")

    def heal(self, host: Host) -> None:
        _ip("link", "set", host.veth_host, "up")

    # ---- teardown ----------------------------------------------------------------------------------
    def close(self) -> None:
        if self._closed:
            return
        self._closed = True
        for host in self.hosts.values():
            for p in host.procs:
                if p.poll() is None:
                    try:
                        p.send_signal(signal.SIGCONT)  # a stopped process cannot die of SIGKILL's wait
                        p.kill()
                    except ProcessLookupError:
                        pass
            # Whatever else runs there (a service's spawned workers): killed before the namespace goes.
            pids = _ip("netns", "pids", host.ns, check=False).stdout.split()
            for pid in pids:
                with contextlib.suppress(ProcessLookupError, ValueError):
                    os.kill(int(pid), signal.SIGKILL)
            for p in host.procs:
                with contextlib.suppress(subprocess.TimeoutExpired):
                    p.wait(timeout=10)
        deadline = time.monotonic() + 10
        for host in self.hosts.values():
            while _ip("netns", "pids", host.ns, check=False).stdout.split() and time.monotonic() < deadline:
                time.sleep(0.1)
            _ip("netns", "del", host.ns, check=False)
            _ip("link", "del", host.veth_host, check=False)
        _forward(self.bridge, "-D")
        _ip("link", "del", self.bridge, check=False)

    def __enter__(self) -> Network:
        return self

    def __exit__(
        self, exc_type: type[BaseException] | None, exc: BaseException | None, tb: TracebackType | None
    ) -> None:
        self.close()
