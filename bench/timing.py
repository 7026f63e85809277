"""Shared timing for the benches: the median rate over several rounds."""

from __future__ import annotations

import os
import re
import socket
import statistics
import threading
import time
from collections.abc import Callable
from typing import Any


def rate(fn: Callable[[], object], reps: int) -> float:
    """Calls per second of fn over one round of reps calls."""
    t0 = time.perf_counter()
    for _ in range(reps):
        fn()
    return reps / (time.perf_counter() - t0)


def median_rate(fn: Callable[[], object], reps: int, rounds: int = 5) -> float:
    return statistics.median(rate(fn, reps) for _ in range(rounds))


def interleaved_median_rates(
    fns: dict[str, Callable[[], object]], reps: int, rounds: int = 5, warmup: int = 0
) -> dict[str, float]:
    """Median calls/s of each fn, the rounds taken in turn (a, b, a, b, ...), after `warmup` untimed
    calls of each.

    On a shared machine a burst of load then hits every contender alike, instead of all rounds of
    whichever one ran during it; the ratio of the medians is what to read.
    """
    for fn in fns.values():
        for _ in range(warmup):
            fn()
    rounds_fns = {name: (lambda fn=fn: rate(fn, reps)) for name, fn in fns.items()}
    return {name: m for name, (m, _) in interleaved_median_round_rates(rounds_fns, rounds).items()}


def interleaved_median_round_rates(
    rounds_fns: dict[str, Callable[[], float]], rounds: int = 5, warmup: int = 0
) -> dict[str, tuple[float, list[float]]]:
    """Like interleaved_median_rates, for contenders whose one call is a whole timed round that returns
    its own rate (units/s), e.g. a stream that is only done once every message is acknowledged.

    Returns each contender's (median, every round's rate), the rounds taken in turn after `warmup`
    untimed rounds of each.
    """
    for fn in rounds_fns.values():
        for _ in range(warmup):
            fn()
    rates: dict[str, list[float]] = {name: [] for name in rounds_fns}
    for _ in range(rounds):
        for name, fn in rounds_fns.items():
            rates[name].append(fn())
    return {name: (statistics.median(r), r) for name, r in rates.items()}


def bench_line(name: str, ours: float, baseline: float, unit: str, digits: int = 0) -> str:
    """The one line every bench prints per figure."""
    return (
        f"bench {name}: ours={ours:.{digits}f} baseline={baseline:.{digits}f} "
        f"ratio={ours / baseline:.3f} unit={unit}"
    )


def proc_cpu_s(pid: int) -> float:
    """User + system CPU seconds a process has used so far, all its threads (Linux /proc; 0.0 elsewhere)."""
    cpu = _stat_cpu_s(f"/proc/{pid}/stat")
    return 0.0 if cpu is None else cpu[1]


def steal_s(cpu: int) -> float:
    """Seconds the hypervisor has kept CPU `cpu` from this VM so far (the steal column of /proc/stat; 0.0
    where there is none). Coarse: counted in clock ticks (usually 10 ms)."""
    try:
        with open("/proc/stat") as f:
            for line in f:
                if line.startswith(f"cpu{cpu} "):
                    return int(line.split()[8]) / os.sysconf("SC_CLK_TCK")
    except (OSError, ValueError, IndexError):
        pass
    return 0.0


def child_pids(pid: int) -> list[int]:
    """The direct children of a process (Linux /proc; [] elsewhere or when it is gone)."""
    try:
        with open(f"/proc/{pid}/task/{pid}/children") as f:
            return [int(x) for x in f.read().split()]
    except OSError:
        return []


def _stat_cpu_s(path: str) -> tuple[str, float] | None:
    """(name, utime + stime in seconds) of a /proc stat file; None when it cannot be read."""
    try:
        with open(path) as f:
            head, rest = f.read().rsplit(")", 1)
    except OSError:
        return None
    fields = rest.split()
    return head.split("(", 1)[1], (int(fields[11]) + int(fields[12])) / os.sysconf("SC_CLK_TCK")


def thread_cpu_s(pid: int) -> dict[str, float]:
    """CPU seconds so far of each thread of a process, summed by thread name (Linux /proc; {} elsewhere).

    Zenoh names its runtime threads (rx, tx, net, app, acc, ...); Python threads keep the process's name;
    the main thread is `main`."""
    out: dict[str, float] = {}
    try:
        tids = os.listdir(f"/proc/{pid}/task")
    except OSError:
        return out
    for tid in tids:
        cpu = _stat_cpu_s(f"/proc/{pid}/task/{tid}/stat")
        if cpu is None:
            continue
        name = "main" if tid == str(pid) else re.sub(r"[-_]?\d+$", "", cpu[0]) or "?"
        out[name] = out.get(name, 0.0) + cpu[1]
    return out


# ---- shared by the benches that run services in spawned processes ------------------------------------
def free_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def local_stop(stop: Any) -> threading.Event:
    """A threading.Event set when the multiprocessing `stop` is: a service checks its stop event on every
    loop, and a multiprocessing Event's is_set() takes a cross-process lock (~40 us under cProfile) where
    the real CLIs use a threading.Event."""
    local = threading.Event()
    threading.Thread(target=lambda: (stop.wait(), local.set()), daemon=True).start()
    return local


def quiet_logs() -> None:
    import logging

    logging.basicConfig(level=logging.WARNING, format="%(asctime)s %(levelname)s %(name)s: %(message)s")


def join_or_terminate(procs: list[Any], timeout_s: float = 60.0) -> None:
    """Join spawned processes (their stop event is already set); terminate any that overrun."""
    for p in procs:
        if p.pid is None:  # never started (a bench that failed while starting its processes)
            continue
        p.join(timeout_s)
        if p.exitcode is None:
            p.terminate()
            p.join(10)
