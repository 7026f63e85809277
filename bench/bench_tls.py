"""What security costs: inserts and learner batches through a real shard, mutual TLS + access control
against the same shard over plain TCP, in the same run (issue 8; docs/security.md).

Two ReplayService shard processes, each on its own Zenoh network (a TLS network refuses plain TCP):
- plain: security off, the loopback default;
- tls: `bus.security.tls=true` with certificates from shared.security.certs and the generated access-control
  rules on every session (the shard as `replay`, the driver's senders as `actor` and `learner`).
Figures, each the median of ROUNDS rounds taken in turn with its baseline (bench/timing.py):
- tls_insert50: transitions/s of an AckedSender stream of 50-row fragments (bench_wire's OursInsert);
- tls_learner_batch512: learner iterations/s: a 512-row sample query, decode, priority publish
  (bench_wire's OursBatch).
The write-ahead log is off in both, so the transport's share, and hence TLS's, is as large as it gets.
"""

from __future__ import annotations

import argparse
import multiprocessing as mp
import os
import shutil
import tempfile

import numpy as np
from bench_wire import (
    ACT,
    BATCH,
    BATCHES_PER_ROUND,
    CAPACITY,
    FRAGS_PER_ROUND,
    OBS,
    ROUNDS,
    CpuMeter,
    OursBatch,
    OursInsert,
    _columns,
    serve_shard,
    wait_alive,
)
from timing import bench_line, free_port, interleaved_median_round_rates, join_or_terminate, rate

from shared.bus.session import open_session
from shared.config import load_config
from shared.protocol.keys import Keys
from shared.protocol.messages import RunSpec
from shared.security import certs


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--rounds", type=int, default=ROUNDS)
    args = ap.parse_args()
    tag = f"bt{os.getpid()}"
    out = tempfile.mkdtemp(prefix="der-bench-tls-")
    certs_dir = os.path.join(out, "certs")
    certs.init(certs_dir)
    common = [f"out_dir={out}", "replay.num_shards=1", f"replay.capacity_total={CAPACITY}",
              "der.enabled=false", "bus.lease_ms=3000", "persist.enabled=false"]  # fmt: skip
    overrides = {
        "plain": [f"run_id={tag}plain", f"bus.hub=tcp/127.0.0.1:{free_port()}", *common],
        "tls": [f"run_id={tag}tls", f"bus.hub=tcp/127.0.0.1:{free_port()}", *common, "bus.security.tls=true",
                f"bus.security.certs_dir={certs_dir}"],
    }  # fmt: skip
    cfgs = {k: load_config(None, ov) for k, ov in overrides.items()}
    keys = {k: Keys(c.run_id) for k, c in cfgs.items()}
    print(f"# plain: {cfgs['plain'].bus.hub}; tls: mutual TLS + access control, certificates in {certs_dir}")
    # The driver's sessions open first and hold each network's hub; the shards connect to them.
    senders = {k: open_session(c.bus, "actor", c.run_id) for k, c in cfgs.items()}
    learners = {
        "plain": senders["plain"],
        "tls": open_session(cfgs["tls"].bus, "learner", cfgs["tls"].run_id),
    }
    ctx = mp.get_context("spawn")
    stop = ctx.Event()
    procs = [
        ctx.Process(target=serve_shard, args=(overrides[k], stop, None), name=f"shard-{k}") for k in cfgs
    ]
    contenders: list = []
    try:
        for p in procs:
            p.start()
        for k in cfgs:
            wait_alive(senders[k], keys[k], "replay", "0", procs)
        cols = _columns(np.random.default_rng(0), 50)
        inserts = {k: OursInsert(senders[k], keys[k], cols, f"w-{k}") for k in cfgs}
        contenders += inserts.values()
        for c in inserts.values():
            c.round(200)  # warm-up: numba's first calls in the shard, the first puts
        pid = {k: p.pid for k, p in zip(cfgs, procs, strict=True)}
        meters = {k: CpuMeter(inserts[k].round, pid[k], FRAGS_PER_ROUND) for k in cfgs}
        res = interleaved_median_round_rates(meters, rounds=args.rounds, warmup=1)
        for k, (_, r) in res.items():
            print(
                f"#   insert rounds {k}: {', '.join(f'{x:.0f}' for x in r)}; {meters[k].summary('fragment')}"
            )
        spec = RunSpec(OBS, ACT, max_sample_batch=4 * BATCH)
        batches = {k: OursBatch(learners[k], keys[k], spec, cfgs[k]) for k in cfgs}
        contenders += batches.values()
        for fn in batches.values():
            for _ in range(50):
                fn()
        bmeters = {
            k: CpuMeter(lambda fn=fn: rate(fn, BATCHES_PER_ROUND), pid[k], BATCHES_PER_ROUND)
            for k, fn in batches.items()
        }
        bres = interleaved_median_round_rates(bmeters, rounds=args.rounds)
        for k, (_, r) in bres.items():
            print(f"#   batch rounds {k}: {', '.join(f'{x:.0f}' for x in r)}; {bmeters[k].summary('batch')}")
        print(bench_line("tls_insert50", res["tls"][0], res["plain"][0], "transitions/s"))
        print(bench_line("tls_learner_batch512", bres["tls"][0], bres["plain"][0], "batches/s"))
    finally:
        stop.set()
        for c in contenders:
            c.close()
        join_or_terminate(procs)
        for s in {id(s): s for s in [*senders.values(), *learners.values()]}.values():
            s.close()
        shutil.rmtree(out, ignore_errors=True)


if __name__ == "__main__":
    main()
