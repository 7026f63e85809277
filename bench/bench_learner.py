"""Learner speed: our DDPG.update against a bare hand-written torch DDPG step, the same nets, one thread.

1. learner_update256: `DDPG.update` (services/learner/algorithms/ddpg.py) called in a loop on pre-made numpy
   batches of 256 (obs 13, act 6, 64x64 MLPs from shared/nets.py), against a minimal torch step on
   pre-made tensors: target Q without grad, critic Huber loss with IS weights, Adam step, actor loss
   -mean(Q(s, pi(s))), Adam step; no validation, no L2, no target-copy bookkeeping, no metrics, no
   priorities out. The bare loop's Adam is the fastest of torch's CPU implementations (for-loop,
   foreach, fused), measured here first. learner_update256_trusted: `DDPG.update` as the learner calls
   it (packed-row views its feeder validated, `checked=True`, losses read every few updates).
2. learner_service256 (`--service`): the LearnerService end to end in a spawned process, fed over Zenoh
   by real ReplayService shard processes filled past learning_starts, ddpg.updates/s over a fixed window
   (read from its stats over the wire) against the same bare loop, the CPU of the learner and of its
   feeder process (which samples, decodes and normalises the batches and sends the priorities), and a
   cProfile breakdown of the learner's training thread.

Each figure is the median of ROUNDS rounds taken in turn with its baseline (bench/timing.py); for the
service, a window of it and a round of the bare loop (the learner paused with SIGSTOP, so the shards
are idle too) alternate. "When it has a core to itself" (issue 7): unless --no-pin, every thread of
the learner's process is pinned to the last CPU and everything else (shards, the learner's feeder,
this process) to the others; the bare loop runs on the learner's CPU while the learner is paused.
learner_service256_2shard_unstolen: the same windows and rounds, each divided by the time the host left
that CPU to this VM (its steal time in /proc/stat taken out): on this VM the hypervisor takes 0-15% of
a CPU away, more while the other CPU is busy (the service's windows) than while it idles (the bare
rounds), which wall-clock rates count against the learner.
learner_service256_2shard_inlearner: the same learner process against itself with the bare loop's step
(BareDDPG.step, |TD| from it going back as priorities) in place of DDPG.update, switched by a signal, a
window of each per round (which comes first alternates): the same core, feeder, shards, slots and loop,
so the ratio is what the service costs beyond the step. The bare step runs as slowly inside the
learner as DDPG.update does there (docs/benchmarks.md, the learner): the gap to the bare rounds above
is in the conditions of the learner's CPU while the data plane runs beside it (on this VM a bare loop
slowed by 10% when the whole flow ran on the other CPU), not in the learner's code.
Comment lines (#) give every round, the CPU each process used (from /proc) and the profile.
"""

from __future__ import annotations

import argparse
import contextlib
import copy
import cProfile
import multiprocessing as mp
import os
import pstats
import shutil
import signal
import statistics
import tempfile
import threading
import time
from collections.abc import Callable
from typing import Any

import numpy as np
import torch
from timing import (
    bench_line,
    child_pids,
    free_port,
    interleaved_median_rates,
    join_or_terminate,
    local_stop,
    proc_cpu_s,
    quiet_logs,
    steal_s,
    thread_cpu_s,
)
from torch.nn import functional as F

from services.learner.algorithms.ddpg import DDPG, DDPGConfig
from services.learner.service import METRICS_EVERY_UPDATES
from shared.nets import Actor, Critic
from shared.protocol.transitions import pack_columns

OBS, ACT, HIDDEN, BATCH = 13, 6, (64, 64), 256
ROUNDS, REPS, N_BATCHES = 7, 200, 16


def make_batches(n: int, rows: int, seed: int = 0) -> list[tuple[dict[str, np.ndarray], np.ndarray]]:
    """Normalised-looking float32 batches with IS weights, as the learner hands DDPG.update."""
    rng = np.random.default_rng(seed)
    out = []
    for _ in range(n):
        b = {
            "obs": rng.standard_normal((rows, OBS)),
            "action": rng.uniform(-1, 1, (rows, ACT)),
            "reward": rng.standard_normal(rows),
            "next_obs": rng.standard_normal((rows, OBS)),
            "done": (rng.random(rows) < 0.02).astype(np.float64),
            "discount": np.full(rows, 0.99**3),
        }
        out.append(
            ({k: v.astype(np.float32) for k, v in b.items()}, rng.uniform(0.2, 1, rows).astype(np.float32))
        )
    return out


class BareDDPG:
    """The minimal torch DDPG step: the same nets and learning rates, nothing else."""

    def __init__(self, adam: dict[str, bool], seed: int = 0, hidden: tuple[int, ...] = HIDDEN):
        torch.manual_seed(seed)
        self.actor, self.critic = Actor(OBS, ACT, hidden), Critic(OBS, ACT, hidden)
        self.actor_t = copy.deepcopy(self.actor).requires_grad_(False)
        self.critic_t = copy.deepcopy(self.critic).requires_grad_(False)
        self.aopt = torch.optim.Adam(self.actor.parameters(), lr=1e-3, **adam)
        self.copt = torch.optim.Adam(self.critic.parameters(), lr=1e-3, **adam)

    def step(self, t: dict[str, torch.Tensor], td: bool = False) -> torch.Tensor | None:
        """One update; with `td`, returns q - y (the in-learner arm hands its |TD| back as priorities)."""
        with torch.no_grad():
            q_next = self.critic_t(t["next_obs"], self.actor_t(t["next_obs"]))
            y = t["reward"] + t["discount"] * (1.0 - t["done"]) * q_next
        q = self.critic(t["obs"], t["action"])
        critic_loss = (t["weights"] * F.huber_loss(q, y, reduction="none", delta=1.0)).mean()
        self.copt.zero_grad()
        critic_loss.backward()
        self.copt.step()
        actor_loss = -0.1 * self.critic(t["obs"], self.actor(t["obs"])).mean()
        self.aopt.zero_grad()
        actor_loss.backward()
        self.aopt.step()
        return (q - y).detach() if td else None


def as_tensors(batches: list[tuple[dict[str, np.ndarray], np.ndarray]]) -> list[dict[str, torch.Tensor]]:
    return [
        {**{k: torch.from_numpy(v) for k, v in b.items()}, "weights": torch.from_numpy(w)} for b, w in batches
    ]


def cycle(fn: Callable[[Any], object], items: list[Any]) -> Callable[[], None]:
    """A no-argument call that applies fn to the next item, round robin."""
    it = [0]

    def call() -> None:
        i = it[0]
        it[0] = (i + 1) % len(items)
        fn(items[i])

    return call


ADAMS = {"for-loop": {"foreach": False}, "foreach": {"foreach": True}, "fused": {"fused": True}}


def fastest_bare(tensors: list[dict[str, torch.Tensor]], rounds: int) -> tuple[str, dict[str, float]]:
    bares = {name: BareDDPG(kw) for name, kw in ADAMS.items()}
    rates = interleaved_median_rates(
        {name: cycle(b.step, tensors) for name, b in bares.items()}, reps=REPS // 2, rounds=rounds, warmup=20
    )
    return max(rates, key=rates.get), rates


def update_bench(rounds: int) -> None:
    torch.set_num_threads(1)
    batches = make_batches(N_BATCHES, BATCH)
    tensors = as_tensors(batches)
    adam, adam_rates = fastest_bare(tensors, max(3, rounds // 2))
    print(
        f"# bare loop Adam variants (updates/s): {', '.join(f'{k} {v:.0f}' for k, v in adam_rates.items())}"
    )
    ours = DDPG(OBS, ACT, DDPGConfig(hidden=HIDDEN), seed=0)
    trusted = DDPG(OBS, ACT, DDPGConfig(hidden=HIDDEN), seed=0)
    bare = BareDDPG(ADAMS[adam])
    packed = [(dict(pack_columns(b)), w) for b, w in batches]  # the packed-row views the learner trains on
    count = [0]

    def as_the_service_calls_it(b: tuple[dict[str, np.ndarray], np.ndarray]) -> None:
        count[0] += 1
        trusted.update(*b, checked=True, metrics=count[0] % METRICS_EVERY_UPDATES == 0)

    rates = interleaved_median_rates(
        {"ours": cycle(lambda b: ours.update(*b), batches), "trusted": cycle(as_the_service_calls_it, packed),
         "bare": cycle(bare.step, tensors)},
        reps=REPS, rounds=rounds, warmup=20,
    )  # fmt: skip
    print("# learner_update256: DDPG.update validating its input and reading its losses every update;")
    print(f"# learner_update256_trusted: as the learner calls it (validated by the feeder, losses read every "
          f"{METRICS_EVERY_UPDATES} updates), on packed-row views")  # fmt: skip
    print(bench_line("learner_update256", rates["ours"], rates["bare"], "updates/s"))
    print(bench_line("learner_update256_trusted", rates["trusted"], rates["bare"], "updates/s"))


# ---- the LearnerService end to end ------------------------------------------------------------------
WINDOW_S = 6.0  # one timed window of the service
BARE_ROUND_S = 3.0  # one timed round of the bare loop
LEARNING_STARTS = 20_000
FILL_ROWS = 30_000  # over the shards, before the learner may start
FRAG = 50
# Where the learner's time goes: each category is the cumulative time of these functions (by file and
# name) inside the profiled window, as a share of the main loop's (Service.run) time in that window.
CATEGORIES = {
    "update (DDPG.update)": [("base.py", "update")],
    "handing |TD| back to the feeder (_tell_feeder)": [("service.py", "_tell_feeder")],
    "publishing weights (_publish_weights)": [("service.py", "_publish_weights")],
    "reading the feeder's pipe (FeederLink.messages)": [("link.py", "messages")],
    "waiting for batches (FeederLink.wait, Inbox.get)": [("link.py", "wait"), ("inbox.py", "get")],
}


def serve_shard(overrides: list[str], shard_id: int, stop: Any) -> None:
    quiet_logs()
    from services.replay.service import ReplayService
    from shared.config import load_config
    from shared.spec import run_spec

    cfg = load_config(None, overrides)
    ReplayService(cfg, run_spec(cfg), shard_id).run(local_stop(stop))


BARE_IN_LEARNER, OURS_IN_LEARNER = signal.SIGRTMIN + 1, signal.SIGRTMIN + 2


def _in_learner_step(svc: Any) -> None:
    """Gives the learner a second step function: after BARE_IN_LEARNER, each of its updates is the bare
    loop's step (BareDDPG, built here) on the batch the feeder handed it, |TD| from that step going back
    as priorities; after OURS_IN_LEARNER, DDPG.update again. Everything else (the process, its feeder,
    the shards, the loop, the slots) stays as it is, so the two arms differ only in the step."""
    from services.learner.algorithms.base import as_tensors  # the views DDPG.update makes of a checked batch

    ddpg, ours = svc.algo, svc.algo.update
    bare = BareDDPG(ADAMS["fused"])
    mode = ["ours"]

    def update(batch: Any, weights: np.ndarray, *, checked: bool = False, metrics: bool = True) -> Any:
        if mode[0] == "ours":
            return ours(batch, weights, checked=checked, metrics=metrics)
        td = bare.step(as_tensors(batch, weights), td=True)
        assert td is not None  # noqa: S101 (td=True)
        td_abs = td.abs().numpy()
        ddpg.updates += 1
        ddpg.samples_trained += int(td_abs.shape[0])
        m = ("critic_loss", "actor_loss", "mean_q", "td_abs_mean", "samples_trained", "target_updates")
        return ({k: 0.0 for k in m} if metrics else {}), td_abs

    ddpg.update = update

    def set_mode(signum: int, _frame: Any) -> None:
        mode[0] = "bare" if signum == BARE_IN_LEARNER else "ours"

    signal.signal(BARE_IN_LEARNER, set_mode)
    signal.signal(OURS_IN_LEARNER, set_mode)


def serve_learner(overrides: list[str], stop: Any, profile_path: str) -> None:
    """The LearnerService; SIGUSR1 starts cProfile of its main thread, SIGUSR2 stops it and saves it;
    BARE_IN_LEARNER / OURS_IN_LEARNER switch its step (_in_learner_step)."""
    quiet_logs()
    from services.learner.service import LearnerService
    from shared.config import load_config
    from shared.spec import run_spec

    cfg = load_config(None, overrides)
    prof = cProfile.Profile()
    began = [0.0, 0.0]

    def start(*_: Any) -> None:
        began[:] = [time.perf_counter(), time.thread_time()]
        prof.enable()

    def save(*_: Any) -> None:
        prof.disable()
        wall, cpu = time.perf_counter() - began[0], time.thread_time() - began[1]
        prof.dump_stats(profile_path)
        with open(profile_path + ".times", "w") as f:
            f.write(f"{wall} {cpu}")

    signal.signal(signal.SIGUSR1, start)
    signal.signal(signal.SIGUSR2, save)
    svc = LearnerService(cfg, run_spec(cfg))
    _in_learner_step(svc)
    svc.run(local_stop(stop))


def _learner_stats(session: Any, keys: Any) -> dict[str, Any] | None:
    from shared.bus.session import payload_bytes
    from shared.protocol.messages import Stats, StatsRequest, decode_message

    for r in session.get(keys.stats("learner", "0"), payload=StatsRequest().encode(), timeout=3.0):
        if r.ok is not None:
            msg = decode_message(payload_bytes(r.ok), (Stats,))
            return msg.data
    return None


def _wait(pred: Any, timeout: float, what: str, procs: list[Any]) -> Any:
    deadline = time.monotonic() + timeout
    while True:
        v = pred()
        if v:
            return v
        if any(p.exitcode is not None for p in procs):
            raise RuntimeError(f"a bench process exited while waiting for {what}")
        if time.monotonic() > deadline:
            raise RuntimeError(f"timed out waiting for {what}")
        time.sleep(0.2)


def _fill(session: Any, keys: Any, shards: int, rows: int) -> None:
    """FILL_ROWS transitions over the shards, acknowledged (as actor workers would send them)."""
    from shared.bus.delivery import AckedSender
    from shared.protocol.messages import ExperienceFragment

    rng = np.random.default_rng(7)
    sender = AckedSender(session, "filler", keys, timeout_s=5.0, max_unacked=64, max_attempts=10)
    stop = threading.Event()
    try:
        for i in range(rows // FRAG):
            cols = {
                "obs": rng.standard_normal((FRAG, OBS)), "action": rng.uniform(-1, 1, (FRAG, ACT)),
                "reward": rng.standard_normal(FRAG), "next_obs": rng.standard_normal((FRAG, OBS)),
                "done": (rng.random(FRAG) < 0.02).astype(np.float64), "discount": np.full(FRAG, 0.99**3),
            }  # fmt: skip
            sender.wait_capacity(stop)
            seq = sender.next_seq()
            frag = ExperienceFragment(
                sender="filler", incarnation=sender.incarnation, seq=seq, worker=0, policy_version=0,
                columns={k: v.astype(np.float32) for k, v in cols.items()},
            )  # fmt: skip
            sender.send(seq, frag.encode(), keys.shard_insert(i % shards))
            sender.poll()
        if not sender.flush(120.0):
            raise RuntimeError(f"fill: not all acknowledged: {sender.counts}")
    finally:
        sender.close()


def _print_breakdown(path: str) -> None:
    st = pstats.Stats(path)
    cum: dict[tuple[str, str], float] = {}
    calls: dict[tuple[str, str], int] = {}
    for (file, _line, name), (_cc, nc, _tt, ct, _callers) in st.stats.items():
        key = (os.path.basename(file), name)
        if ct > cum.get(key, -1.0):
            cum[key], calls[key] = ct, nc
    with open(path + ".times") as f:
        total, cpu = (float(x) for x in f.read().split())
    print(
        f"# learner main thread, profiled window of {total:.1f} s wall, {cpu:.1f} s of it on a CPU "
        "(cProfile adds its own overhead):"
    )
    shown = 0.0
    for label, fns in CATEGORIES.items():
        t = sum(cum.get(f, 0.0) for f in fns)
        n = sum(calls.get(f, 0) for f in fns)
        shown += t
        print(f"#   {label}: {100 * t / total:.1f}% ({n} calls, {1e3 * t / max(n, 1):.2f} ms each)")
    rest = 100 * (total - shown) / total
    print(f"#   the rest (dispatch, tick, stats, iteration closing, the loop): {rest:.1f}%")
    print("# top functions by own time:")
    st.sort_stats("tottime").print_stats(15)


def _cmdline(pid: int) -> bytes:
    try:
        with open(f"/proc/{pid}/cmdline", "rb") as f:
            return f.read()
    except OSError:
        return b""


def _pin_all(pid: int, cpus: set[int]) -> None:
    """Every thread of a process onto `cpus` (threads started later inherit it from theirs)."""
    for tid in os.listdir(f"/proc/{pid}/task"):
        with contextlib.suppress(OSError):  # a thread that just ended
            os.sched_setaffinity(int(tid), cpus)


def _pin_main(pid: int, own: set[int], rest: set[int]) -> None:
    """A process's main thread onto `own`, its other threads (Zenoh's runtime, ...) onto `rest`."""
    for tid in os.listdir(f"/proc/{pid}/task"):
        with contextlib.suppress(OSError):
            os.sched_setaffinity(int(tid), own if int(tid) == pid else rest)


def service_bench(rounds: int, shards: int, extra: list[str], pin: bool, main_only: bool = False) -> None:
    from shared.bus.session import open_session
    from shared.config import load_config
    from shared.protocol.keys import Keys

    torch.set_num_threads(1)
    tag = f"bl{os.getpid()}"
    out = tempfile.mkdtemp(prefix="der-bench-learner-")
    overrides = [
        f"run_id={tag}", f"bus.hub=tcp/127.0.0.1:{free_port()}", f"out_dir={out}",
        f"replay.num_shards={shards}", "replay.capacity_total=200000", "der.enabled=false",
        "persist.enabled=false", f"learner.train_batch_size={BATCH}",
        f"learner.learning_starts={LEARNING_STARTS}",
        "learner.hidden=[64,64]", "learner.torch_threads=1", "stop.success_rate=null",
        "bus.lease_ms=10000",  # the learner is paused (SIGSTOP) during the bare loop's rounds
        *extra,
    ]  # fmt: skip
    cfg = load_config(None, overrides)
    keys = Keys(cfg.run_id)
    session = open_session(cfg.bus)  # first: holds the hub
    ctx = mp.get_context("spawn")
    stop = ctx.Event()
    prof_path = os.path.join(out, "learner.prof")
    procs = [
        ctx.Process(target=serve_shard, args=(overrides, k, stop), name=f"shard-{k}") for k in range(shards)
    ]
    learner = ctx.Process(target=serve_learner, args=(overrides, stop, prof_path), name="learner")
    batches = make_batches(N_BATCHES, BATCH, seed=3)
    bare = BareDDPG(ADAMS["fused"])
    bare_step = cycle(bare.step, as_tensors(batches))
    for _ in range(20):
        bare_step()
    ours_r: list[float] = []
    inlearner_r: list[float] = []  # per round: windows of the learner running the bare loop's step
    inlearner_cpu: list[float] = []
    bare_r: list[float] = []
    bare_cpu: list[float] = []  # per round: the bare loop's CPU seconds per update (steal not counted)
    ours_free: list[float] = []  # per window / round: updates per second the host left the learner's CPU
    bare_free: list[float] = []
    steal_share: dict[str, list[float]] = {"service": [], "bare": []}
    cpu: list[list[float]] = []  # per window: cores used by each process, learner CPU s, updates
    threads: list[dict[str, float]] = []  # per window: cores used by each thread (by name) of the learner
    try:
        for p in procs:
            p.start()
        for k in range(shards):
            key = keys.alive("replay", str(k))
            _wait(lambda key=key: any(r.ok is not None for r in session.liveliness().get(key, timeout=1.0)),
                  120, f"shard {k}", procs)  # fmt: skip
        _fill(session, keys, shards, FILL_ROWS)
        learner.start()
        procs.append(learner)
        _wait(lambda: (_learner_stats(session, keys) or {}).get("updates", 0) >= 100, 180, "training", procs)
        feeders = [c for c in child_pids(learner.pid) if b"spawn_main" in _cmdline(c)]  # not its tracker
        pids = [p.pid for p in procs[:-1]] + feeders[:1] + [learner.pid]
        cpus = sorted(os.sched_getaffinity(0))
        own = {cpus[-1]} if pin and len(cpus) > 1 else set(cpus)
        rest = set(cpus) - own or own
        watched = cpus[-1] if len(own) == 1 else None  # the CPU whose steal time is read
        if own != rest:  # the learner's process gets a core to itself; the rest share the others
            for pid in pids[:-1] + [os.getpid()]:
                _pin_all(pid, rest)
            if main_only:
                _pin_main(learner.pid, own, rest)
            else:
                _pin_all(learner.pid, own)
            where = f"CPU {sorted(own)}"
            whom = "its training (main) thread" if main_only else "all its threads"
            print(f"# pinned: the learner ({whom}) on {where}, everything else on {sorted(rest)};"
                  f" the bare loop on {where} while the learner is paused")  # fmt: skip

        def inlearner_window() -> None:
            """The same learner with the bare loop's step in place of DDPG.update, for a window."""
            os.kill(learner.pid, BARE_IN_LEARNER)
            time.sleep(0.5)
            a = _learner_stats(session, keys)
            t0, c0 = time.monotonic(), proc_cpu_s(learner.pid)
            time.sleep(WINDOW_S)
            b = _learner_stats(session, keys)
            t1, c1 = time.monotonic(), proc_cpu_s(learner.pid)
            os.kill(learner.pid, OURS_IN_LEARNER)
            time.sleep(0.5)
            n = b["updates"] - a["updates"]
            inlearner_r.append(n / (t1 - t0))
            inlearner_cpu.append((c1 - c0) / max(n, 1))

        for r in range(rounds):
            if r % 2 == 1:  # which of the two windows comes first alternates from round to round
                inlearner_window()
            # the service over a window, everything running
            a = _learner_stats(session, keys)
            t0, c0, th0 = time.monotonic(), [proc_cpu_s(p) for p in pids], thread_cpu_s(learner.pid)
            s0 = steal_s(watched) if watched is not None else 0.0
            time.sleep(WINDOW_S)
            b = _learner_stats(session, keys)
            t1, c1, th1 = time.monotonic(), [proc_cpu_s(p) for p in pids], thread_cpu_s(learner.pid)
            stolen = (steal_s(watched) - s0) if watched is not None else 0.0
            threads.append({k: (th1[k] - th0.get(k, 0.0)) / (t1 - t0) for k in th1})
            n = b["updates"] - a["updates"]
            ours_r.append(n / (t1 - t0))
            ours_free.append(n / max(t1 - t0 - stolen, 1e-9))
            steal_share["service"].append(stolen / (t1 - t0))
            cpu.append([(y - x) / (t1 - t0) for x, y in zip(c0, c1, strict=True)] + [c1[-1] - c0[-1], n])
            if r % 2 == 0:
                inlearner_window()
            # the bare loop, the learner paused (so the shards are idle too)
            os.kill(learner.pid, signal.SIGSTOP)
            os.sched_setaffinity(0, own)  # this thread only: the learner's core, while it is paused
            try:
                s0 = steal_s(watched) if watched is not None else 0.0
                n, t0, c0 = 0, time.perf_counter(), time.thread_time()
                while time.perf_counter() - t0 < BARE_ROUND_S:
                    bare_step()
                    n += 1
                dt = time.perf_counter() - t0
                stolen = (steal_s(watched) - s0) if watched is not None else 0.0
                bare_r.append(n / dt)
                bare_free.append(n / max(dt - stolen, 1e-9))
                steal_share["bare"].append(stolen / dt)
                bare_cpu.append((time.thread_time() - c0) / n)
            finally:
                os.sched_setaffinity(0, rest)
                os.kill(learner.pid, signal.SIGCONT)
            time.sleep(1.0)  # its in-flight queries settle
        o, bb = statistics.median(ours_r), statistics.median(bare_r)
        print(bench_line(f"learner_service{BATCH}_{shards}shard", o, bb, "updates/s"))
        if watched is not None:
            # The same, per second the host left the learner's CPU to this VM: its steal time (the time the
            # hypervisor ran something else there) taken out of each window and each bare round.
            print(bench_line(f"learner_service{BATCH}_{shards}shard_unstolen", statistics.median(ours_free),
                             statistics.median(bare_free), "updates/s"))  # fmt: skip
            print(
                f"#   steal on CPU {watched}: "
                + "; ".join(f"{k} {', '.join(f'{100 * x:.0f}%' for x in v)}" for k, v in steal_share.items())
            )
        # The learner against itself running the bare loop's step (same process, feeder, shards and loop):
        # what the service costs beyond the step, whatever the host does to the learner's CPU.
        print(bench_line(f"learner_service{BATCH}_{shards}shard_inlearner", o, statistics.median(inlearner_r),
                         "updates/s"))  # fmt: skip
        print(f"#   service windows: {', '.join(f'{x:.0f}' for x in ours_r)}")
        print(f"#   windows, the learner running the bare step: {', '.join(f'{x:.0f}' for x in inlearner_r)}")
        print(f"#   bare rounds: {', '.join(f'{x:.0f}' for x in bare_r)}")
        use = [statistics.median(w[i] for w in cpu) for i in range(len(pids))]
        per_update = statistics.median(1e6 * w[-2] / max(w[-1], 1) for w in cpu)
        feeder = f", its feeder {use[shards]:.2f}" if feeders else ""
        print(
            f"#   CPU in use during the windows (cores, median): learner {use[-1]:.2f}{feeder}, shards "
            f"{', '.join(f'{u:.2f}' for u in use[:shards])}; learner CPU per update {per_update:.0f} us "
            f"(the bare loop: {1e6 / statistics.median(bare_r):.0f} us)"
        )
        # CPU time per update, the learner's against the bare loop's on the same core: what the software
        # costs, whatever share of the core the host lets each have (this VM's steal time varies a lot)
        bare_us = 1e6 * statistics.median(bare_cpu)
        print(f"#   CPU per update: learner {per_update:.0f} us, bare loop {bare_us:.0f} us (CPU time); "
              f"bare / learner = {bare_us / per_update:.3f}")  # fmt: skip
        inl_us = 1e6 * statistics.median(inlearner_cpu)
        print(f"#   CPU per update, the learner running the bare step: {inl_us:.0f} us; "
              f"bare-in-learner / learner = {inl_us / per_update:.3f}")  # fmt: skip
        names = sorted(
            {k for w in threads for k in w}, key=lambda k: -statistics.median(w.get(k, 0) for w in threads)
        )
        print("#   the learner's threads (cores, median): " + ", ".join(
            f"{k} {statistics.median(w.get(k, 0.0) for w in threads):.3f}" for k in names))  # fmt: skip
        # one profiled window (cProfile slows it; not timed)
        os.kill(learner.pid, signal.SIGUSR1)
        time.sleep(WINDOW_S)
        os.kill(learner.pid, signal.SIGUSR2)
        _wait(lambda: os.path.exists(prof_path + ".times"), 30, "the learner's profile", procs)
        time.sleep(0.5)
        final = _learner_stats(session, keys)
        print(f"# learner counters: { {k: v for k, v in final.items() if not isinstance(v, dict)} }")
    finally:
        stop.set()
        join_or_terminate(procs)
        session.close()
    try:
        _print_breakdown(prof_path)
    finally:
        shutil.rmtree(out, ignore_errors=True)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--rounds", type=int, default=ROUNDS)
    ap.add_argument("--service", action="store_true", help="also the LearnerService end to end over Zenoh")
    ap.add_argument("--shards", type=int, default=2, help="shard processes feeding the service")
    ap.add_argument("--only-service", action="store_true", help="skip the update bench")
    ap.add_argument("--set", action="append", default=[], metavar="KEY=VALUE",
                    help="a service-run config override, e.g. learner.requests_in_flight=4")  # fmt: skip
    ap.add_argument("--no-pin", action="store_true",
                    help="do not give the learner (and the bare loop) the last CPU to itself")  # fmt: skip
    ap.add_argument("--pin-main-only", action="store_true",
                    help="give the last CPU to the learner's training thread only; its other threads "
                         "(Zenoh's) share the other CPUs")  # fmt: skip
    args = ap.parse_args()
    if not args.only_service:
        update_bench(args.rounds)
    if args.service or args.only_service:
        service_bench(args.rounds, args.shards, args.set, pin=not args.no_pin, main_only=args.pin_main_only)


if __name__ == "__main__":
    main()
