"""Memory at the paper's scale: 2,000,000 transitions over 6 replay shard processes (obs 13, action 6).

Starts 6 real `der-replay` processes (python -m services.replay, point-insertion's obs 13 / action 6)
with replay.capacity_total=2000000 and replay.num_shards=6 (333,333 slots each), persistence off, DER
off and no demo structure (every slot is an agent slot, so `shard.size` can reach the capacity), on a
fresh run id and hub port. This process holds the hub and fills every shard over Zenoh with an
AckedSender, in fragments of 50 rows, as an actor worker does, until each shard's stats query
(`der/<run>/replay/<k>/stats`) reports size == capacity.

Resident memory of each shard process (VmRSS of /proc/<pid>/status, PSS of /proc/<pid>/smaps_rollup) is
read three times: empty (started, nothing stored), warm (one fragment stored: the compiled insert loops
of services/replay/sumtree.py are loaded or compiled) and full. A shard allocates and touches all of its
storage when it starts (services/replay/buffer.py), so "empty" already holds it; what a process costs
without storage is read off a reference shard of 100 slots in a run of its own, warm as the others.
Per stored transition: (full - reference) / transitions stored, against the raw bytes of one
transition (six float32 columns: 13 + 6 + 1 + 13 + 1 + 1 = 35 floats = 140 B). Total: the sum of the
6 shards' VmRSS (and PSS) when full, against the raw bytes of the 2M transitions.

    .venv/bin/python bench/bench_memory.py [--capacity-total 2000000] [--shards 6]
"""

from __future__ import annotations

import argparse
import os
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))

from timing import free_port  # noqa: E402

from services.replay.buffer import ReplayShard  # noqa: E402
from shared.bus.delivery import AckedSender  # noqa: E402
from shared.bus.liveness import LiveSet  # noqa: E402
from shared.bus.session import open_session, payload_bytes  # noqa: E402
from shared.config import BusConfig  # noqa: E402
from shared.protocol.keys import Keys  # noqa: E402
from shared.protocol.messages import ExperienceFragment, Stats, StatsRequest, decode_message  # noqa: E402
from shared.protocol.transitions import random_columns  # noqa: E402

OBS, ACT, FRAG = 13, 6, 50
RAW_BYTES = 4 * (OBS + ACT + 1 + OBS + 1 + 1)  # 140
MIB = 1024 * 1024
CONFIG = ROOT / "configs" / "point-insertion.yaml"


def memory(pid: int) -> dict[str, int]:
    """VmRSS, RssAnon, RssFile, RssShmem (from /proc/<pid>/status) and PSS (smaps_rollup) in bytes."""
    out = {}
    for ln in Path(f"/proc/{pid}/status").read_text().splitlines():
        key = ln.split(":")[0]
        if key in ("VmRSS", "RssAnon", "RssFile", "RssShmem"):
            out[key] = int(ln.split()[1]) * 1024
    for ln in Path(f"/proc/{pid}/smaps_rollup").read_text().splitlines():
        if ln.startswith("Pss:"):
            out["Pss"] = int(ln.split()[1]) * 1024
    return out


def all_at(session, keys: Keys, n: int, size: int) -> bool:
    """True once every one of the n shards answers its stats query with this size."""
    sizes = shard_sizes(session, keys, n)
    return len(sizes) == n and all(s == size for s in sizes.values())


def shard_sizes(session, keys: Keys, n: int) -> dict[int, int]:
    sizes = {}
    for k in range(n):
        for reply in session.get(keys.stats("replay", str(k)), payload=StatsRequest().encode(), timeout=5.0):
            if reply.ok is not None:
                sizes[k] = int(decode_message(payload_bytes(reply.ok), (Stats,)).data["shard"]["size"])
    return sizes


def fragments(rng: np.random.Generator, count: int, rows: int) -> list[dict[str, np.ndarray]]:
    """`count` distinct fragments of random rows (reused: the shard de-duplicates by seq, not content)."""
    out = []
    for _ in range(count):
        out.append(random_columns(rng, OBS, ACT, rows))
    return out


def allocated_per_slot(capacity: int) -> dict[str, float]:
    """Bytes per slot that a shard of `capacity` allocates, by structure (from the arrays' nbytes)."""
    shard = ReplayShard(capacity=capacity, obs_dim=OBS, act_dim=ACT, demo_capacity=0, der_enabled=False)
    return {
        "columns": sum(a.nbytes for a in shard._data.values()) / capacity,
        "uid": shard.uid.nbytes / capacity,
        "source": shard.source.nbytes / capacity,
        "sum tree": shard._tree._nodes.nbytes / capacity,
    }


def wait_until(pred, timeout_s: float, what: str) -> None:
    deadline = time.monotonic() + timeout_s
    while not pred():
        if time.monotonic() > deadline:
            raise TimeoutError(f"timed out after {timeout_s:g} s waiting for {what}")
        time.sleep(0.2)


def fill(keys: Keys, n_shards: int, capacity: int, sender: AckedSender, start_rows: dict[int, int]) -> float:
    """Send every shard the rows it still lacks; returns the seconds the sends and acks took."""
    rng = np.random.default_rng(7)
    pool = fragments(rng, 32, FRAG)
    need = {k: capacity - start_rows.get(k, 0) for k in range(n_shards)}
    total = sum(need.values())
    stop = threading.Event()
    t0 = last = time.monotonic()
    sent_rows = 0
    i = 0
    while any(need.values()):
        for k in range(n_shards):
            if need[k] == 0:
                continue
            rows = min(FRAG, need[k])
            cols = pool[i % len(pool)]
            if rows < FRAG:
                cols = {c: v[:rows] for c, v in cols.items()}
            i += 1
            sender.wait_capacity(stop)
            seq = sender.next_seq()
            msg = ExperienceFragment(sender=sender.sender_id, incarnation=sender.incarnation, seq=seq,
                                     worker=0, policy_version=-1, columns=cols)  # fmt: skip
            sender.send(seq, msg.encode(), keys.shard_insert(k))
            sender.poll()
            need[k] -= rows
            sent_rows += rows
        now = time.monotonic()
        if now - last >= 10.0:
            last = now
            rate = sent_rows / (now - t0)
            print(f"  sent {sent_rows:>9,}/{total:,} rows ({100 * sent_rows / total:5.1f}%), "
                  f"{rate:,.0f} rows/s, ~{(total - sent_rows) / rate:.0f} s left; {sender.counts}",
                  flush=True)  # fmt: skip
    if not sender.flush(timeout_s=120.0):
        raise RuntimeError(f"{sender.in_flight} fragments still unacknowledged after 120 s: {sender.counts}")
    return time.monotonic() - t0


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--capacity-total", type=int, default=2_000_000)
    ap.add_argument("--shards", type=int, default=6)
    args = ap.parse_args()
    n, total_cap = args.shards, args.capacity_total
    capacity = total_cap // n
    port = free_port()
    hub = f"tcp/127.0.0.1:{port}"
    run_id = f"benchmem-{os.getpid()}-{int(time.time())}"
    keys = Keys(run_id)
    overrides = [
        f"replay.capacity_total={total_cap}", f"replay.num_shards={n}", "persist.enabled=false",
        "der.enabled=false", "replay.structure=none", f"bus.hub={hub}",
    ]  # fmt: skip
    logdir = Path(tempfile.mkdtemp(prefix="bench_memory-"))
    print(f"bench_memory: {n} shards of {capacity:,} slots (obs {OBS}, action {ACT}), run {run_id}, "
          f"hub {hub}, shard logs in {logdir}", flush=True)  # fmt: skip
    session = open_session(BusConfig(hub=hub))  # first on the host: this process holds the hub
    live = LiveSet(session, keys, "replay")
    sender: AckedSender | None = None
    ref_sender: AckedSender | None = None
    procs: list[subprocess.Popen] = []
    ref: subprocess.Popen | None = None
    logs = []
    try:
        ref_keys = Keys(f"{run_id}-ref")
        ref_overrides = [*overrides, "replay.capacity_total=100", "replay.num_shards=1"]
        for k, rid, ovr in [*((k, run_id, overrides) for k in range(n)), (0, ref_keys.run_id, ref_overrides)]:
            cmd = [sys.executable, "-m", "services.replay", str(CONFIG), "--run-id", rid,
                   "--shard-id", str(k), "--log-level", "WARNING"]  # fmt: skip
            for o in ovr:
                cmd += ["--set", o]
            logs.append(open(logdir / f"replay-{rid}-{k}.log", "wb"))  # noqa: SIM115 - closed in finally
            procs.append(subprocess.Popen(cmd, cwd=ROOT, stdout=logs[-1], stderr=subprocess.STDOUT,
                                          stdin=subprocess.DEVNULL))  # fmt: skip
        ref = procs.pop()  # the reference shard: not one of the n
        wait_until(lambda: len(live.members()) == n, 300.0, f"{n} shards' liveliness tokens")
        wait_until(lambda: len(shard_sizes(session, keys, n)) == n, 60.0, "every shard's stats")
        wait_until(lambda: len(shard_sizes(session, ref_keys, 1)) == 1, 60.0, "the reference shard's stats")
        time.sleep(2.0)
        empty = {k: memory(p.pid) for k, p in enumerate(procs)}
        print(f"all {n} shards up; empty VmRSS {[round(m['VmRSS'] / MIB, 1) for m in empty.values()]} MiB")

        sender = AckedSender(session, "benchmem", keys, timeout_s=10.0, max_unacked=128, max_attempts=20)
        # Warm-up: one fragment per shard, so the compiled insert path is in memory before "warm".
        fill(keys, n, FRAG, sender, {})
        ref_sender = AckedSender(
            session, "benchmem", ref_keys, timeout_s=10.0, max_unacked=8, max_attempts=20
        )
        fill(ref_keys, 1, FRAG, ref_sender, {})
        wait_until(lambda: all_at(session, keys, n, FRAG), 60.0, "warm-up")
        wait_until(lambda: all_at(session, ref_keys, 1, FRAG), 60.0, "the reference shard's warm-up")
        time.sleep(1.0)
        warm = {k: memory(p.pid) for k, p in enumerate(procs)}
        reference = memory(ref.pid)
        print(f"reference shard (100 slots, one fragment) VmRSS {reference['VmRSS'] / MIB:.1f} MiB, "
              f"RssAnon {reference['RssAnon'] / MIB:.1f} MiB")  # fmt: skip
        print(f"warm (50 rows each) VmRSS {[round(m['VmRSS'] / MIB, 1) for m in warm.values()]} MiB; "
              f"filling {n} x {capacity - FRAG:,} rows over Zenoh", flush=True)  # fmt: skip
        seconds = fill(keys, n, capacity, sender, {k: FRAG for k in range(n)})
        wait_until(lambda: all_at(session, keys, n, capacity), 120.0, "every shard full")
        sizes = {k: capacity for k in range(n)}  # every shard answered with this size
        time.sleep(2.0)
        full = {k: memory(p.pid) for k, p in enumerate(procs)}
        stored = sum(sizes.values())
        print(f"filled {stored:,} transitions in {seconds:.0f} s ({stored / seconds:,.0f}/s over Zenoh); "
              f"sender {sender.counts}")  # fmt: skip
    finally:
        for snd in (sender, ref_sender):
            if snd is not None:
                snd.close()
        live.close()
        if ref is not None:
            procs.append(ref)
        for p in procs:
            if p.poll() is None:
                p.terminate()
        for p in procs:
            try:
                p.wait(timeout=20)
            except subprocess.TimeoutExpired:
                p.kill()
                p.wait()
        for f in logs:
            f.close()
        session.close()

    print(f"\n{'shard':>5} {'size':>9} {'RSS empty':>10} {'RSS warm':>9} {'RSS full':>9} {'PSS full':>9}   "
          f"full - reference: {'anon':>7} {'file':>7} {'shmem':>7}   {'B/transition':>12} "
          f"{'anon B/tr':>9}")  # fmt: skip
    per, per_anon = [], []
    for k in range(n):
        e, w, f = empty[k], warm[k], full[k]
        rows = sizes[k]
        d = {m: (f[m] - reference[m]) for m in ("VmRSS", "RssAnon", "RssFile", "RssShmem")}
        per.append(d["VmRSS"] / rows)
        per_anon.append(d["RssAnon"] / rows)
        print(f"{k:>5} {sizes[k]:>9,} {e['VmRSS'] / MIB:>9.1f}M {w['VmRSS'] / MIB:>8.1f}M "
              f"{f['VmRSS'] / MIB:>8.1f}M {f['Pss'] / MIB:>8.1f}M   {'':>17} {d['RssAnon'] / MIB:>6.1f}M "
              f"{d['RssFile'] / MIB:>6.1f}M {d['RssShmem'] / MIB:>6.1f}M   {per[-1]:>12.1f} "
              f"{per_anon[-1]:>9.1f}")  # fmt: skip
    alloc = allocated_per_slot(capacity)
    print("allocated per slot by a shard (nbytes / capacity): "
          + ", ".join(f"{k} {v:.1f} B" for k, v in alloc.items())
          + f"; total {sum(alloc.values()):.1f} B (all of it written at construction, so resident in 'empty' "
          "already)")  # fmt: skip
    ours = float(np.mean(per))
    print(f"anonymous memory (the shard's own heap and arrays, no Zenoh shared-memory mappings) per "
          f"transition: {np.mean(per_anon):.1f} B")  # fmt: skip
    print(f"bench memory_per_transition: ours={ours:.1f} baseline={RAW_BYTES} ratio={ours / RAW_BYTES:.3f} "
          "unit=bytes")  # fmt: skip
    raw_mib = stored * RAW_BYTES / MIB
    rss_total = sum(m["VmRSS"] for m in full.values()) / MIB
    pss_total = sum(m["Pss"] for m in full.values()) / MIB
    print(f"bench memory_2M_6shards_total: ours={rss_total:.1f} baseline={raw_mib:.1f} "
          f"ratio={rss_total / raw_mib:.3f} unit=MiB")  # fmt: skip
    print(f"bench memory_2M_6shards_pss_total: ours={pss_total:.1f} baseline={raw_mib:.1f} "
          f"ratio={pss_total / raw_mib:.3f} unit=MiB")  # fmt: skip
    empty_total = sum(m["VmRSS"] for m in empty.values()) / MIB
    mem_total = next(
        int(ln.split()[1]) * 1024 for ln in Path("/proc/meminfo").read_text().splitlines()
        if ln.startswith("MemTotal:")
    ) / MIB  # fmt: skip
    print(f"6 shards: {empty_total:.0f} MiB RSS empty, {rss_total:.0f} MiB full ({pss_total:.0f} MiB PSS), "
          f"{100 * rss_total / mem_total:.1f}% of this host's {mem_total / 1024:.1f} GiB")  # fmt: skip
    return 0


if __name__ == "__main__":
    sys.exit(main())
