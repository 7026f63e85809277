"""The cost of durability: the write-ahead log on every insert, checkpoints, restore and WAL replay.

Every shard appends each fragment it accepts to its WAL before acking (shared/service/persist.py,
StateDir.log;
an unbuffered write, fsync every persist.wal_fsync_s) and checkpoints its whole state periodically. On
a shard of the paper's size (2M / 6 = 333,333 slots, obs 13, action 6, full, random priorities):

(a) insert: ReplayShard.add of a 50-row fragment alone (baseline) vs add + StateDir.log of that
    fragment's wire bytes (ExperienceFragment(...).encode(), tagged as the service does) + the 1 s
    fsync check, in transitions/s (interleaved rounds, medians); and the same two around the decode
    the service does first (decode_message + Dedup + add [+ log]), for the WAL's share of a real insert;
(b) checkpoint: shard.state_dict() (the copy the service makes in its loop) + write_checkpoint (temp
    file, BLAKE2b, fsync, rename, fsync of the directory; in the background thread in the service),
    seconds and MB, vs np.save of the same six columns into one file with fsync;
(c) restore: read_checkpoint + load_state_dict into a fresh shard vs np.load of that file, each cold
    (the file's pages dropped from the page cache with posix_fadvise DONTNEED) and warm;
(d) WAL replay: ReplayService's own restore (services/replay/service.py: read the segment, decode each
    record, de-duplicate, add) of a segment of WAL_RECORDS fragments, cold, in records/s, in a fresh
    process, with the peak RSS it adds (VmHWM reset through /proc/self/clear_refs).

Files go under runs/ (where a run's state lives); everything written is removed at the end. Then the
cost of a checkpoint interval: disk per shard, write seconds per hour, restore time, for a few rates.

    .venv/bin/python bench/bench_persist.py
"""

from __future__ import annotations

import argparse
import json
import os
import shutil
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))
sys.path.insert(0, str(Path(__file__).resolve().parent))

from timing import interleaved_median_rates  # noqa: E402

from services.replay.buffer import ReplayShard  # noqa: E402
from services.replay.service import WAL_FRAGMENT, ReplayService  # noqa: E402
from shared.bus.delivery import Dedup  # noqa: E402
from shared.bus.session import new_incarnation  # noqa: E402
from shared.config import load_config  # noqa: E402
from shared.protocol.messages import ExperienceFragment, decode_message  # noqa: E402
from shared.protocol.transitions import COLUMNS, random_columns  # noqa: E402
from shared.service.durable import state_dir  # noqa: E402
from shared.service.persist import StateDir, read_checkpoint, tagged, write_checkpoint  # noqa: E402
from shared.spec import run_spec  # noqa: E402

OBS, ACT, FRAG = 13, 6, 50
ROUNDS, ADD_REPS = 25, 400
CKPT_REPS = 5
WAL_RECORDS = 20_000
MB = 1e6


def columns(rng: np.random.Generator, n: int) -> dict[str, np.ndarray]:
    return random_columns(rng, OBS, ACT, n)


def full_shard(cfg, rng: np.random.Generator) -> ReplayShard:
    """A 333,333-slot shard (der off: all agent slots), every slot written, random priorities."""
    shard = ReplayShard.for_run(cfg, OBS, ACT, 0)
    chunk = columns(rng, 10_000)
    while shard.size < shard.capacity:
        shard.add(chunk)
    idx = np.arange(shard.capacity)
    shard.update_priorities(idx, shard.uid[idx], rng.exponential(1.0, shard.capacity))
    return shard


def drop_cache(path: Path) -> None:
    """Evict one file's (clean, fsynced) pages from the page cache, so the next read comes from disk."""
    fd = os.open(path, os.O_RDONLY)
    try:
        os.posix_fadvise(fd, 0, 0, os.POSIX_FADV_DONTNEED)
    finally:
        os.close(fd)


def proc_status(key: str) -> int:
    """A field of /proc/self/status in bytes (VmRSS, VmHWM)."""
    for ln in Path("/proc/self/status").read_text().splitlines():
        if ln.startswith(key + ":"):
            return int(ln.split()[1]) * 1024
    raise KeyError(key)


def reset_peak_rss() -> int:
    """Reset this process's peak RSS (VmHWM) to its current RSS (Linux: 5 > /proc/self/clear_refs)."""
    Path("/proc/self/clear_refs").write_text("5")
    return proc_status("VmRSS")


def npsave(path: Path, cols: dict[str, np.ndarray]) -> int:
    with open(path, "wb") as f:
        for k in COLUMNS:
            np.save(f, cols[k])
        f.flush()
        os.fsync(f.fileno())
    return path.stat().st_size


def npload(path: Path) -> dict[str, np.ndarray]:
    with open(path, "rb") as f:
        return {k: np.load(f) for k in COLUMNS}


def timed(fn):
    t0 = time.perf_counter()
    out = fn()
    return time.perf_counter() - t0, out


def bench_insert(cfg, shard: ReplayShard, work: Path, rng: np.random.Generator) -> dict[str, float]:
    spec = run_spec(cfg)
    frags = [columns(rng, FRAG) for _ in range(64)]
    inc = new_incarnation()
    payloads = [
        ExperienceFragment(sender="bench.w0", incarnation=inc, seq=i + 1, worker=0, policy_version=0,
                           columns=c).encode()
        for i, c in enumerate(frags)
    ]  # fmt: skip
    records = [tagged(WAL_FRAGMENT, p) for p in payloads]
    sd = StateDir(work / "insert", "replay-0", fsync_s=cfg.persist.wal_fsync_s)
    sd.start_fresh()
    dedup_a, dedup_b = Dedup(), Dedup()
    i = {"a": 0, "b": 0, "c": 0, "d": 0}
    seq = {"c": 0, "d": 0}

    def add_only():
        j = i["a"] = (i["a"] + 1) % 64
        shard.add(frags[j])

    def add_wal():
        j = i["b"] = (i["b"] + 1) % 64
        shard.add(frags[j])
        sd.log(records[j])
        sd.maybe_sync(time.monotonic())

    def service_path(dedup: Dedup, key: str, wal: bool):
        def fn():
            j = i[key] = (i[key] + 1) % 64
            seq[key] += 1
            frag = decode_message(payloads[j], (ExperienceFragment,), spec, cfg.bus.max_payload_bytes)
            if not dedup.seen(frag.sender, frag.incarnation, seq[key]):
                shard.add(frag.columns)
                if wal:
                    sd.log(records[j])
                    sd.maybe_sync(time.monotonic())

        return fn

    rates = interleaved_median_rates(
        {"add": add_only, "add+wal": add_wal, "decode+add": service_path(dedup_a, "c", False),
         "decode+add+wal": service_path(dedup_b, "d", True)},
        ADD_REPS, rounds=ROUNDS, warmup=50,
    )  # fmt: skip
    wal_bytes = sd.wal_bytes
    sd.close()
    out = {k: v * FRAG for k, v in rates.items()}
    out["record_bytes"] = float(np.mean([len(r) + 8 for r in records]))
    out["wal_bytes_written"] = float(wal_bytes)
    return out


def bench_checkpoint(cfg, shard: ReplayShard, work: Path) -> dict[str, float]:
    res: dict[str, list[float]] = {k: [] for k in (
        "state_dict_s", "write_s", "npsave_s", "read_cold_s", "load_s", "npload_cold_s", "read_warm_s",
        "npload_warm_s")}  # fmt: skip
    size = npsize = 0
    for r in range(CKPT_REPS):
        ck = work / f"ckpt-{r}.ckpt"
        npy = work / f"cols-{r}.npy"
        t, (meta, arrays) = timed(shard.state_dict)
        res["state_dict_s"].append(t)
        t, size = timed(lambda ck=ck, meta=meta, arrays=arrays: write_checkpoint(ck, meta, arrays))
        res["write_s"].append(t)
        del arrays
        t, npsize = timed(lambda npy=npy: npsave(npy, shard._data))
        res["npsave_s"].append(t)
        for p in (ck, npy):
            drop_cache(p)
        t, (meta2, arrays2) = timed(lambda ck=ck: read_checkpoint(ck))
        res["read_cold_s"].append(t)
        fresh = ReplayShard.for_run(cfg, OBS, ACT, 0)
        t, _ = timed(lambda fresh=fresh, m=meta2, a=arrays2: fresh.load_state_dict(m, a))
        res["load_s"].append(t)
        assert fresh.size == shard.size and fresh.priority_sum() == shard.priority_sum()
        del fresh, arrays2
        t, cols = timed(lambda npy=npy: npload(npy))
        res["npload_cold_s"].append(t)
        assert all(np.array_equal(cols[k], shard._data[k]) for k in COLUMNS)
        del cols
        t, (_, arrays3) = timed(lambda ck=ck: read_checkpoint(ck))
        res["read_warm_s"].append(t)
        del arrays3
        t, _ = timed(lambda npy=npy: npload(npy))
        res["npload_warm_s"].append(t)
        ck.unlink()
        npy.unlink()
    out = {k: statistics.median(v) for k, v in res.items()}
    out["ckpt_bytes"] = float(size)
    out["npy_bytes"] = float(npsize)
    return out


def bench_wal_replay(cfg, work: Path, rng: np.random.Generator) -> dict[str, float]:
    """ReplayService's restore of a WAL-only state dir of WAL_RECORDS fragments (cold)."""
    frags = [columns(rng, FRAG) for _ in range(64)]
    inc = new_incarnation()
    sd = StateDir(state_dir(cfg, "replay-0"), "replay-0")
    sd.start_fresh()
    for s in range(1, WAL_RECORDS + 1):
        msg = ExperienceFragment(sender="bench.w0", incarnation=inc, seq=s, worker=0, policy_version=0,
                                 columns=frags[s % 64])  # fmt: skip
        sd.log(tagged(WAL_FRAGMENT, msg.encode()))
    wal_bytes = sd.wal_bytes
    sd.close()
    seg = next(iter(StateDir(state_dir(cfg, "replay-0"), "replay-0").files("wal").values()))
    drop_cache(seg)
    # In a fresh process, so its peak RSS is the restore's alone (not heap this process already holds).
    out = subprocess.run(
        [sys.executable, __file__, "--restore-child", cfg.out_dir, cfg.run_id], cwd=ROOT, check=True,
        capture_output=True, text=True,
    ).stdout.strip().splitlines()[-1]  # fmt: skip
    child = json.loads(out)
    assert child["wal_fragments"] == WAL_RECORDS, child
    return {"records": float(WAL_RECORDS), "wal_bytes": float(wal_bytes), "seconds": child["seconds"],
            "rows": float(child["wal_fragment_rows"]), "peak_rss_bytes": float(child["peak_rss_bytes"]),
            "rss_before": float(child["rss_before"])}  # fmt: skip


def restore_child(out_dir: str, run_id: str) -> int:
    """Child of bench_wal_replay: restore shard 0 of that run dir, print time and peak RSS as JSON."""
    cfg = bench_config(Path(out_dir), run_id)
    spec = run_spec(cfg)
    before = reset_peak_rss()
    t, svc = timed(lambda: ReplayService(cfg, spec, 0, restore=True))
    peak = proc_status("VmHWM") - before
    restored = dict(svc.durable.restored)
    svc.close()
    print(json.dumps({"seconds": t, "peak_rss_bytes": peak, "rss_before": before,
                      "wal_fragments": restored["wal_fragments"],
                      "wal_fragment_rows": restored["wal_fragment_rows"]}))  # fmt: skip
    return 0


def bench_config(work: Path, run_id: str):
    return load_config(
        str(ROOT / "configs" / "point-insertion.yaml"),
        [f"run_id={run_id}", f"out_dir={work}", "replay.capacity_total=2000000", "replay.num_shards=6",
         "der.enabled=false", "replay.structure=none"],
    )  # fmt: skip


def line(name: str, ours: float, base: float, unit: str) -> None:
    print(f"bench {name}: ours={ours:.4g} baseline={base:.4g} ratio={ours / base:.3f} unit={unit}")


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--rates", default="150,2000,20000",
                    help="transitions/s per shard to cost the checkpoint intervals at")  # fmt: skip
    ap.add_argument("--wal-caps", default="64,128,256",
                    help="persist.checkpoint_wal_bytes values (MiB) to cost (default 256)")  # fmt: skip
    ap.add_argument("--restore-child", nargs=2, metavar=("OUT_DIR", "RUN_ID"), help=argparse.SUPPRESS)
    args = ap.parse_args()
    if args.restore_child:
        return restore_child(*args.restore_child)
    (ROOT / "runs").mkdir(exist_ok=True)
    work = Path(tempfile.mkdtemp(prefix="bench_persist-", dir=ROOT / "runs"))
    cfg = bench_config(work, f"benchpersist{os.getpid()}")
    rng = np.random.default_rng(3)
    try:
        t, shard = timed(lambda: full_shard(cfg, rng))
        print(f"shard of {shard.capacity:,} slots filled in {t:.1f} s; files under {work}", flush=True)
        ins = bench_insert(cfg, shard, work, rng)
        print(f"(a) insert, transitions/s (median of {ROUNDS} interleaved rounds of {ADD_REPS} fragments): "
              + ", ".join(f"{k} {v:,.0f}" for k, v in ins.items() if "+" in k or k == "add")
              + f"; a WAL record is {ins['record_bytes']:.0f} B per {FRAG}-row fragment "
              f"({ins['record_bytes'] / FRAG:.1f} B per transition)", flush=True)  # fmt: skip
        us = 1e6 * FRAG * (1 / ins["add+wal"] - 1 / ins["add"])
        print(f"    the WAL adds {us:.1f} us per fragment")
        ck = bench_checkpoint(cfg, shard, work)
        print(f"(b) checkpoint (median of {CKPT_REPS}): state_dict {ck['state_dict_s']:.3f} s + "
              f"write_checkpoint {ck['write_s']:.3f} s, {ck['ckpt_bytes'] / MB:.1f} MB; np.save of the six "
              f"columns + fsync {ck['npsave_s']:.3f} s, {ck['npy_bytes'] / MB:.1f} MB")  # fmt: skip
        print(f"(c) restore: read_checkpoint cold {ck['read_cold_s']:.3f} s / warm {ck['read_warm_s']:.3f} s "
              f"+ load_state_dict {ck['load_s']:.3f} s; np.load cold {ck['npload_cold_s']:.3f} s / warm "
              f"{ck['npload_warm_s']:.3f} s")  # fmt: skip
        wal = bench_wal_replay(cfg, work, rng)
        rate = wal["records"] / wal["seconds"]
        print(f"(d) WAL replay: {wal['records']:,.0f} records ({wal['wal_bytes'] / MB:.0f} MB, "
              f"{wal['rows']:,.0f} rows) restored by ReplayService in {wal['seconds']:.2f} s: {rate:,.0f} "
              f"records/s, {wal['wal_bytes'] / MB / wal['seconds']:.0f} MB/s; peak RSS during the restore "
              f"{wal['peak_rss_bytes'] / MB:.0f} MB above the {wal['rss_before'] / MB:.0f} MB before it, "
              f"in a fresh process ({wal['peak_rss_bytes'] / wal['wal_bytes']:.2f} x the WAL; the new "
              "333,333-slot shard included)")  # fmt: skip
        del shard
    finally:
        shutil.rmtree(work, ignore_errors=True)

    line("persist_insert_add50_wal", ins["add+wal"], ins["add"], "transitions/s")
    line("persist_insert_service_path_wal", ins["decode+add+wal"], ins["decode+add"], "transitions/s")
    ckpt_s = ck["state_dict_s"] + ck["write_s"]
    line("persist_checkpoint_333k_s", ckpt_s, ck["npsave_s"], "s")
    line("persist_checkpoint_333k_size", ck["ckpt_bytes"] / MB, ck["npy_bytes"] / MB, "MB")
    restore_cold = ck["read_cold_s"] + ck["load_s"]
    line("persist_restore_333k_cold_s", restore_cold, ck["npload_cold_s"], "s")
    line("persist_restore_333k_warm_s", ck["read_warm_s"] + ck["load_s"], ck["npload_warm_s"], "s")
    print(f"bench persist_wal_replay: ours={rate:.0f} baseline=n/a ratio=n/a unit=records/s")

    # What an interval costs: per shard, keep=2 checkpoints and the WAL from the oldest kept one on.
    rec_b = ins["record_bytes"]
    keep = cfg.persist.keep
    probe = ReplayShard.for_run(cfg, OBS, ACT, 0)
    shard_b = sum(a.nbytes for a in probe._data.values()) + probe.uid.nbytes + probe.source.nbytes
    shard_b += probe._tree._nodes.nbytes
    del probe
    # Restore memory beyond the shard itself, per WAL byte replayed (measured in (d)).
    per_wal_b = (wal["peak_rss_bytes"] - shard_b) / wal["wal_bytes"]
    print(f"\ncost of persist.checkpoint_every_s per shard (keep {keep}; full 333,333-slot shard: checkpoint "
          f"{ck['ckpt_bytes'] / MB:.0f} MB, {ckpt_s:.2f} s to write, restored in {restore_cold:.2f} s; WAL "
          f"{rec_b / FRAG:.0f} B per transition, replayed at {rate * FRAG:,.0f} transitions/s with "
          f"{per_wal_b:.2f} B of peak RSS per WAL byte beyond the {shard_b / MB:.0f} MB shard). 'restore' "
          "is the newest checkpoint plus one whole segment (a refused newest checkpoint doubles the WAL "
          "part)")  # fmt: skip
    print(f"{'wal_bytes':>9} {'rate/shard':>10} {'every_s':>7} {'WAL/segment':>11} {'ckpt every':>10} "
          f"{'write s/h':>9} {'ckpt MB/h':>9} {'WAL MB/h':>8} {'disk max':>9} {'restore':>8} "
          f"{'restore peak':>12}")  # fmt: skip
    for cap_mib in (int(x) for x in args.wal_caps.split(",")):
        wal_cap = cap_mib * 2**20
        for r in (float(x) for x in args.rates.split(",")):
            wal_per_s = r / FRAG * rec_b
            for every in (60.0, 300.0, 900.0, 3600.0):
                seg = min(every * wal_per_s, wal_cap)  # a segment ends at the interval or at the WAL bound
                period = seg / wal_per_s
                # Disk: `keep` checkpoints plus the WAL since the oldest kept one (up to `keep` segments).
                disk = keep * ck["ckpt_bytes"] + keep * seg
                restore = restore_cold + seg / rec_b / rate
                peak = shard_b + per_wal_b * seg
                print(f"{cap_mib:>6}MiB {r:>10,.0f} {every:>7.0f} {seg / MB:>9.1f}MB {period:>9.0f}s "
                      f"{3600 / period * ckpt_s:>9.1f} {3600 / period * ck['ckpt_bytes'] / MB:>9.0f} "
                      f"{3600 * wal_per_s / MB:>8.0f} {disk / MB:>7.0f}MB {restore:>7.1f}s "
                      f"{peak / MB:>10.0f}MB")  # fmt: skip
    return 0


if __name__ == "__main__":
    sys.exit(main())
