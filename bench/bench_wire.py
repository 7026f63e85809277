"""Wire speed: the column codec in one process, then our data plane over real Zenoh between processes.

1. wire_batch512_roundtrip: our column encoding of a 512-transition batch against one map per
   transition (FACTS.md: the way not to do it), encode + decode-with-validation, in the same run.
2. Over Zenoh on loopback, each process spawned with its own session (this one holds the hub):
   - wire_insert50[_nopersist]: transitions/s of an AckedSender stream of 50-row ExperienceFragments
     (obs 13, act 6) into a real ReplayService shard process, with the write-ahead log on (the default)
     and off, against raw Zenoh moving the same bytes in the same pattern: payloads of the fragment's
     size published BLOCK to a subscriber in another process whose thread answers each with an ack of
     our Ack's size, at most `actor.max_unacked` (64) unacknowledged;
   - wire_learner_batch512: learner iterations/s, one at a time: a SampleRequest query answered by the
     shard with a 512-row SampleBatch (decoded and validated against the run's spec), then a
     PriorityUpdate publish; against raw Zenoh: a query of the same request and reply sizes answered by
     the other process's thread, then a publish of the update's size.
   The raw receiver follows ZENOH.md as the services do (callbacks only enqueue, a thread answers) and
   uses the same session config (shared.bus.session.open_session); only the message layer differs.

Each figure is the median of ROUNDS rounds taken in turn with its baseline (bench/timing.py). Comment
lines (#) give every round's rate and the CPU each side spent per message (receiver: the shard or raw
process, all threads, from /proc; driver: this process), which is what the ratio comes down to here.
`--profile DIR` runs the shard processes under cProfile and prints where their time went.
"""

from __future__ import annotations

import argparse
import cProfile
import multiprocessing as mp
import os
import pstats
import queue
import shutil
import tempfile
import threading
import time
from typing import Any

import msgpack
import numpy as np
from timing import (
    bench_line,
    free_port,
    interleaved_median_round_rates,
    join_or_terminate,
    local_stop,
    median_rate,
    proc_cpu_s,
    quiet_logs,
    rate,
    thread_cpu_s,
)

from shared.bus.delivery import AckedSender
from shared.bus.session import blocking_publisher, open_session, payload_bytes
from shared.config import ActorConfig, RunConfig, load_config
from shared.protocol.fast_codecs import decode_sample_reply, encode_fragment
from shared.protocol.keys import Keys
from shared.protocol.messages import (
    Ack,
    ExperienceFragment,
    PriorityUpdate,
    RunSpec,
    SampleBatch,
    SampleRequest,
    decode_message,
)
from shared.protocol.transitions import pack_columns, random_columns

ROWS = 512
OBS, ACT = 13, 6
FRAG_ROWS, BATCH = 50, 512
ROUNDS = 7
FRAGS_PER_ROUND = 1500
BATCHES_PER_ROUND = 200
MAX_UNACKED = ActorConfig.model_fields["max_unacked"].default  # the workers' window (--max-unacked)
CAPACITY = 400_000


def codec_bench() -> None:
    rng = np.random.default_rng(0)
    cols = random_columns(rng, OBS, ACT, ROWS)
    spec = RunSpec(OBS, ACT, max_fragment_rows=ROWS)
    msg = ExperienceFragment(
        sender="bench", incarnation="0" * 16, seq=1, worker=0, policy_version=0, columns=cols
    )

    def ours() -> None:
        decode_message(msg.encode(), (ExperienceFragment,), spec)

    rows = [{k: v[i].tolist() for k, v in cols.items()} for i in range(ROWS)]

    def per_transition() -> None:
        out = msgpack.unpackb(msgpack.packb(rows))
        {k: np.asarray([r[k] for r in out], np.float32) for k in cols}

    a, b = median_rate(ours, 200), median_rate(per_transition, 20)
    print(f"bench wire_batch512_roundtrip: ours={a:.0f} baseline={b:.0f} ratio={a / b:.1f} unit=batches/s")


# ---- processes -------------------------------------------------------------------------------------


def serve_shard(overrides: list[str], stop: Any, profile_path: str | None) -> None:
    """A ReplayService shard 0 in this (spawned) process until `stop` is set."""
    quiet_logs()
    from services.replay.service import ReplayService
    from shared.spec import run_spec

    cfg = load_config(None, overrides)
    svc = ReplayService(cfg, run_spec(cfg), 0)
    stop = local_stop(stop)
    prof = cProfile.Profile() if profile_path else None
    if prof is not None:
        prof.enable()
    t0, p0 = time.thread_time(), time.process_time()
    try:
        svc.run(stop)
    finally:
        main_s, all_s = time.thread_time() - t0, time.process_time() - p0
        if prof is not None:
            prof.disable()
            prof.dump_stats(profile_path)
        c = svc.counters
        print(
            f"# shard {cfg.run_id}: CPU {all_s:.2f} s in all ({main_s:.2f} s in its main thread, the rest "
            f"in Zenoh's and the callbacks' threads) for {c['fragments_inserted']} fragments inserted "
            f"in {c['insert_bursts']} bursts, and {c['batches_sampled']} batches sampled",
            flush=True,
        )


def serve_raw(overrides: list[str], base: str, sizes: dict[str, int], stop: Any, ready: Any) -> None:
    """The raw Zenoh receiver: acks each insert, answers each sample query, takes each priority update.

    Callbacks only enqueue (ZENOH.md); one thread answers, as a service's does."""
    quiet_logs()
    cfg = load_config(None, overrides)
    session = open_session(cfg.bus)
    q: queue.SimpleQueue[tuple[int, Any]] = queue.SimpleQueue()
    subs = [
        session.declare_subscriber(f"{base}/insert", lambda s: q.put((0, payload_bytes(s)))),
        session.declare_subscriber(f"{base}/priorities", lambda s: q.put((1, payload_bytes(s)))),
        session.declare_queryable(f"{base}/sample", lambda query: q.put((2, query))),
    ]
    ack_pub = blocking_publisher(session, f"{base}/ack")
    ack, reply = os.urandom(sizes["ack"]), os.urandom(sizes["reply"])
    stop = local_stop(stop)
    try:
        deadline = time.monotonic() + 30
        while not ack_pub.matching_status.matching and time.monotonic() < deadline:
            time.sleep(0.01)
        ready.set()
        while not stop.is_set():
            try:
                tag, item = q.get(timeout=0.05)
            except queue.Empty:
                continue
            if tag == 0:
                ack_pub.put(ack)
            elif tag == 2:
                payload_bytes(item)
                item.reply(item.key_expr, reply)
                item.drop()
    finally:
        ack_pub.undeclare()
        for d in subs:
            d.undeclare()
        session.close()


def _by_value(kv: tuple[str, float]) -> float:
    return -kv[1]


class CpuMeter:
    """Wraps a round function: adds up the CPU seconds its receiver process and this process spent."""

    def __init__(self, fn: Any, pid: int, units_per_round: int):
        self.fn, self.pid, self.units = fn, pid, units_per_round
        self.receiver_s = self.driver_s = 0.0
        self.count = 0
        self.by_thread: dict[str, float] = {}

    def __call__(self) -> float:
        r0, d0, t0 = proc_cpu_s(self.pid), time.process_time(), thread_cpu_s(self.pid)
        rate = self.fn()
        self.receiver_s += proc_cpu_s(self.pid) - r0
        self.driver_s += time.process_time() - d0
        for name, s in thread_cpu_s(self.pid).items():
            self.by_thread[name] = self.by_thread.get(name, 0.0) + s - t0.get(name, 0.0)
        self.count += self.units
        return rate

    def summary(self, what: str) -> str:
        n = max(self.count, 1)
        return (
            f"CPU per {what}: receiver {1e6 * self.receiver_s / n:.0f} us, "
            f"driver {1e6 * self.driver_s / n:.0f} us; receiver by thread: "
            + ", ".join(f"{k} {1e6 * v / n:.0f}" for k, v in sorted(self.by_thread.items(), key=_by_value))
        )


def _alive(session: Any, keys: Keys, role: str, instance: str) -> bool:
    return any(r.ok is not None for r in session.liveliness().get(keys.alive(role, instance), timeout=1.0))


def wait_alive(
    session: Any, keys: Keys, role: str, instance: str, procs: list[Any], timeout: float = 120
) -> None:
    deadline = time.monotonic() + timeout
    while not _alive(session, keys, role, instance):
        if any(p.exitcode is not None for p in procs):
            raise RuntimeError(f"a bench process exited before {role}/{instance} was alive")
        if time.monotonic() > deadline:
            raise RuntimeError(f"{role}/{instance} not alive after {timeout} s")
        time.sleep(0.1)


def _columns(rng: np.random.Generator, n: int) -> dict[str, np.ndarray]:
    return random_columns(rng, OBS, ACT, n)


def _sample_batch_like(rng: np.random.Generator) -> SampleBatch:
    """A SampleBatch of the shard's shape and dtypes (its encoded size is the raw reply's)."""
    return SampleBatch(
        shard_id=0, indices=np.arange(BATCH, dtype=np.int64) + CAPACITY // 2,
        uids=np.arange(BATCH, dtype=np.int64) + 10**6, weights=rng.random(BATCH, dtype=np.float32),
        source=np.zeros(BATCH, np.uint8), columns=_columns(rng, BATCH),
    )  # fmt: skip


# ---- contenders -------------------------------------------------------------------------------------
class OursInsert:
    """An AckedSender stream into one shard: each fragment built, encoded, sent, acknowledged."""

    def __init__(self, session: Any, keys: Keys, cols: dict[str, np.ndarray], name: str):
        self.sender = AckedSender(
            session, name, keys, timeout_s=10.0, max_unacked=MAX_UNACKED, max_attempts=5
        )
        self.key = keys.shard_insert(0)
        self.cols = pack_columns(cols)  # packed rows, as the workers' FragmentBuffer hands them out
        self.stop = threading.Event()

    def round(self, n: int = FRAGS_PER_ROUND) -> float:
        s = self.sender
        t0 = time.perf_counter()
        for _ in range(n):
            s.wait_capacity(self.stop)
            seq = s.next_seq()
            # as the workers encode them (the same bytes as ExperienceFragment(...).encode())
            payload = encode_fragment(s.sender_id, s.incarnation, seq, 0, 0, self.cols)
            s.send(seq, payload, self.key)
            s.poll()
        if not s.flush(60.0):
            raise RuntimeError(f"{s.sender_id}: not all acknowledged: {s.counts}")
        dt = time.perf_counter() - t0
        if s.counts["rejected"] or s.counts["dropped"]:
            raise RuntimeError(f"{s.sender_id}: {s.counts}")
        return n * FRAG_ROWS / dt

    def close(self) -> None:
        self.sender.close()


class RawInsert:
    """The same bytes and pattern over bare Zenoh: BLOCK puts, one small ack back each, 64 in flight."""

    def __init__(self, session: Any, base: str, size: int):
        self.payload = os.urandom(size)
        self.free = threading.Semaphore(MAX_UNACKED)
        self.acks = 0
        self.sub = session.declare_subscriber(f"{base}/ack", self._on_ack)
        self.pub = blocking_publisher(session, f"{base}/insert")

    def _on_ack(self, sample: Any) -> None:
        payload_bytes(sample)
        self.acks += 1
        self.free.release()

    def round(self, n: int = FRAGS_PER_ROUND) -> float:
        t0 = time.perf_counter()
        for _ in range(n):
            if not self.free.acquire(timeout=30):
                raise RuntimeError("raw: an ack did not come back within 30 s")
            self.pub.put(self.payload)
        for _ in range(MAX_UNACKED):  # every ack of this round is back
            if not self.free.acquire(timeout=30):
                raise RuntimeError("raw: an ack did not come back within 30 s")
        dt = time.perf_counter() - t0
        for _ in range(MAX_UNACKED):
            self.free.release()
        return n * FRAG_ROWS / dt

    def close(self) -> None:
        self.sub.undeclare()
        self.pub.undeclare()


class OursBatch:
    """One learner iteration's traffic: sample query, decode + validate the batch, publish priorities."""

    def __init__(self, session: Any, keys: Keys, spec: RunSpec, cfg: RunConfig):
        self.session, self.spec, self.max_bytes = session, spec, cfg.bus.max_payload_bytes
        self.key = keys.shard_sample(0)
        self.req = SampleRequest(batch_size=BATCH).encode()
        self.pub = blocking_publisher(session, keys.shard_priorities(0))
        self.td = np.abs(np.random.default_rng(1).standard_normal(BATCH)).astype(np.float32)
        self.reply_sizes: set[int] = set()

    def __call__(self) -> None:
        msg = None
        for r in self.session.get(self.key, payload=self.req, timeout=5.0):
            if r.ok is None:
                raise RuntimeError(f"sample query failed: {payload_bytes(r.err)!r}")
            raw = payload_bytes(r.ok)
            self.reply_sizes.add(len(raw))
            msg = decode_sample_reply(raw, self.spec, self.max_bytes)  # as the learner's feeder does
        if not isinstance(msg, SampleBatch):
            raise RuntimeError(f"expected a SampleBatch, got {msg!r}")
        upd = PriorityUpdate(shard_id=msg.shard_id, indices=msg.indices, uids=msg.uids, priorities=self.td)
        self.pub.put(upd.encode())

    def close(self) -> None:
        self.pub.undeclare()


class RawBatch:
    """A query of the same request and reply sizes, then a publish of the update's size."""

    def __init__(self, session: Any, base: str, sizes: dict[str, int]):
        self.session = session
        self.key = f"{base}/sample"
        self.req, self.update = os.urandom(sizes["request"]), os.urandom(sizes["update"])
        self.pub = blocking_publisher(session, f"{base}/priorities")
        self.reply_size = sizes["reply"]

    def __call__(self) -> None:
        got = 0
        for r in self.session.get(self.key, payload=self.req, timeout=5.0):
            if r.ok is None:
                raise RuntimeError(f"raw query failed: {payload_bytes(r.err)!r}")
            got += len(payload_bytes(r.ok))
        if got != self.reply_size:
            raise RuntimeError(f"raw reply of {got} bytes, expected {self.reply_size}")
        self.pub.put(self.update)

    def close(self) -> None:
        self.pub.undeclare()


# ---- the Zenoh benches ------------------------------------------------------------------------------
def _print_profile(path: str, title: str, top: int = 25) -> None:
    print(f"# profile of {title} (by own time)")
    st = pstats.Stats(path)
    st.sort_stats("tottime").print_stats(top)
    print(f"# profile of {title} (by cumulative time)")
    st.sort_stats("cumulative").print_stats(top)


def zenoh_benches(rounds: int, profile_dir: str | None) -> None:
    tag = f"bw{os.getpid()}"
    out = tempfile.mkdtemp(prefix="der-bench-wire-")
    hub = f"tcp/127.0.0.1:{free_port()}"
    common = [f"bus.hub={hub}", f"out_dir={out}", "replay.num_shards=1", f"replay.capacity_total={CAPACITY}",
              "der.enabled=false", "bus.lease_ms=3000"]  # fmt: skip
    cfg_on = load_config(None, [f"run_id={tag}on", *common])
    cfg_off = load_config(None, [f"run_id={tag}off", *common, "persist.enabled=false"])
    keys_on, keys_off = Keys(cfg_on.run_id), Keys(cfg_off.run_id)
    raw_base = f"der/{tag}raw/bench"
    rng = np.random.default_rng(0)
    cols = _columns(rng, FRAG_ROWS)
    frag_size = len(
        ExperienceFragment(sender="w-on", incarnation="0" * 16, seq=1000, worker=0, policy_version=0,
                           columns=cols).encode()
    )  # fmt: skip
    sizes = {
        "insert": frag_size,
        "ack": len(Ack(receiver="replay/0", incarnation="0" * 16, accepted=[1000], rejected=[]).encode()),
        "request": len(SampleRequest(batch_size=BATCH).encode()),
        "reply": len(_sample_batch_like(rng).encode()),
        "update": len(
            PriorityUpdate(shard_id=0, indices=np.zeros(BATCH, np.int64), uids=np.zeros(BATCH, np.int64),
                           priorities=np.zeros(BATCH, np.float32)).encode()
        ),
    }  # fmt: skip
    print(f"# message sizes (bytes): {sizes}")

    session = open_session(cfg_on.bus)  # first: holds the hub; every spawned process connects to it
    raw_insert = RawInsert(session, raw_base, sizes["insert"])  # its ack subscriber before the receiver
    ctx = mp.get_context("spawn")
    stop, ready = ctx.Event(), ctx.Event()
    prof = {n: os.path.join(profile_dir, f"shard-{n}.prof") if profile_dir else None for n in ("on", "off")}
    procs = [
        ctx.Process(target=serve_shard, args=(cfg_on_ov, stop, prof[n]), name=f"shard-{n}")
        for n, cfg_on_ov in (("on", [f"run_id={tag}on", *common]),
                             ("off", [f"run_id={tag}off", *common, "persist.enabled=false"]))
    ]  # fmt: skip
    procs.append(
        ctx.Process(target=serve_raw, args=([f"run_id={tag}raw", *common], raw_base, sizes, stop, ready))
    )
    contenders: list[Any] = [raw_insert]
    try:
        for p in procs:
            p.start()
        wait_alive(session, keys_on, "replay", "0", procs)
        wait_alive(session, keys_off, "replay", "0", procs)
        if not ready.wait(60):
            raise RuntimeError("the raw receiver did not start")
        ours_on = OursInsert(session, keys_on, cols, "w-on")
        ours_off = OursInsert(session, keys_off, cols, "w-off")
        contenders += [ours_on, ours_off]
        # Warm-up: numba's first calls in the shards, Zenoh's first puts (zenoh#495: a put right after a
        # subscriber appears can be lost; the AckedSender resends it), the raw path's matching.
        for c in (ours_on, ours_off, raw_insert):
            c.round(200)
        driver_prof = cProfile.Profile() if profile_dir else None
        if driver_prof is not None:
            driver_prof.enable()
        meters = {
            "on": CpuMeter(ours_on.round, procs[0].pid, FRAGS_PER_ROUND),
            "off": CpuMeter(ours_off.round, procs[1].pid, FRAGS_PER_ROUND),
            "raw": CpuMeter(raw_insert.round, procs[2].pid, FRAGS_PER_ROUND),
        }
        res = interleaved_median_round_rates(meters, rounds=rounds, warmup=1)
        if driver_prof is not None:
            driver_prof.disable()
            driver_prof.dump_stats(os.path.join(profile_dir, "driver-insert.prof"))
        for name, key in (("wire_insert50", "on"), ("wire_insert50_nopersist", "off")):
            print(bench_line(name, res[key][0], res["raw"][0], "transitions/s"))
        for key, (_, r) in res.items():
            rounds_s = ", ".join(f"{x:.0f}" for x in r)
            print(f"#   insert rounds {key}: {rounds_s}; {meters[key].summary('fragment')}")
        resent = {c.sender.sender_id: c.sender.counts for c in (ours_on, ours_off)}
        print(f"# sender counts: {resent}")

        ours_b = OursBatch(session, keys_on, RunSpec(OBS, ACT, max_sample_batch=4 * BATCH), cfg_on)
        raw_b = RawBatch(session, raw_base, sizes)
        contenders += [ours_b, raw_b]
        for fn in (ours_b, raw_b):
            for _ in range(50):
                fn()
        bmeters = {
            "ours": CpuMeter(lambda: rate(ours_b, BATCHES_PER_ROUND), procs[0].pid, BATCHES_PER_ROUND),
            "raw": CpuMeter(lambda: rate(raw_b, BATCHES_PER_ROUND), procs[2].pid, BATCHES_PER_ROUND),
        }
        bres = interleaved_median_round_rates(bmeters, rounds=rounds)
        print(bench_line("wire_learner_batch512", bres["ours"][0], bres["raw"][0], "batches/s"))
        for key, (_, r) in bres.items():
            print(
                f"#   batch rounds {key}: {', '.join(f'{x:.0f}' for x in r)}; {bmeters[key].summary('batch')}"
            )
        if ours_b.reply_sizes != {sizes["reply"]}:
            print(f"# note: shard replies were {sorted(ours_b.reply_sizes)} bytes, raw {sizes['reply']}")
    finally:
        stop.set()
        for c in contenders:
            c.close()
        join_or_terminate(procs)
        session.close()
        shutil.rmtree(out, ignore_errors=True)
    if profile_dir:
        _print_profile(os.path.join(profile_dir, "driver-insert.prof"), "the driver's insert rounds")
        for n in ("on", "off"):
            _print_profile(prof[n], f"shard persist {n}")


def main() -> None:
    global MAX_UNACKED
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--rounds", type=int, default=ROUNDS)
    ap.add_argument("--profile", metavar="DIR", help="profile the shard processes into DIR and print")
    ap.add_argument("--skip-codec", action="store_true", help="only the Zenoh benches")
    ap.add_argument(
        "--max-unacked",
        type=int,
        default=MAX_UNACKED,
        help="messages in flight, ours and raw alike (default: actor.max_unacked's default)",
    )
    args = ap.parse_args()
    MAX_UNACKED = args.max_unacked
    print(f"# max_unacked: {MAX_UNACKED}")
    if not args.skip_codec:
        codec_bench()
    if args.profile:
        os.makedirs(args.profile, exist_ok=True)
    zenoh_benches(args.rounds, args.profile)


if __name__ == "__main__":
    main()
